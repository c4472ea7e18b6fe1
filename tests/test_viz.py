"""The figures' helpers against brute force."""
import numpy as np
from hypothesis import given, settings, strategies as st

from gacl_jax import viz


@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(st.floats(-1e3, 1e3), st.just(float("nan"))), min_size=1, max_size=30),
       st.integers(1, 8))
def test_smooth_averages_the_finite_points_of_each_trailing_window(values, window):
    """Each point: the mean of the finite values among it and the window - 1 before it (NaN where
    there are none), so that a metric's NaN ("no such task this step") stays a gap, not the rest
    of the curve."""
    y = np.asarray(values)
    got = viz.smooth(y, window)
    for i in range(len(y)):
        part = y[max(0, i - window + 1): i + 1]
        part = part[np.isfinite(part)]
        if part.size:
            np.testing.assert_allclose(got[i], part.mean(), rtol=1e-9, atol=1e-9)
        else:
            assert np.isnan(got[i])


def test_save_figure_stores_a_png_with_a_palette_that_looks_as_matplotlib_drew_it(tmp_path):
    """A committed figure is palette-coded (smaller, for the device's tree limit), and its pixels
    stay within a few levels of matplotlib's own PNG of the same figure (on average under 1.5,
    all but one in a thousand under 40), overlapping bands included."""
    from PIL import Image

    def draw():
        fig, ax = viz.plt.subplots(figsize=(4, 3))
        x = np.linspace(0, 1, 200)
        for i in range(6):
            ax.plot(x, np.sin(6 * x + i), label=str(i))
            ax.fill_between(x, np.sin(6 * x + i) - 0.2, np.sin(6 * x + i) + 0.2, alpha=0.2)
        ax.legend()
        return fig

    plain = tmp_path / "plain.png"
    fig = draw()
    fig.savefig(plain, dpi=80)
    viz.plt.close(fig)
    saved = viz.save_figure(draw(), tmp_path / "figure.png", dpi=80)
    with Image.open(saved) as image, Image.open(plain) as reference:
        assert image.mode == "P" and image.size == reference.size
        got = np.asarray(image.convert("RGB"), float)
        want = np.asarray(reference.convert("RGB"), float)
    error = np.abs(got - want).max(-1)  # per pixel, in levels of 255
    assert error.mean() < 1.5 and np.quantile(error, 0.999) < 40  # a 64-colour palette fails both
    assert saved.stat().st_size < plain.stat().st_size
    assert not viz.plt.get_fignums(), "save_figure closes its figure"
