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
