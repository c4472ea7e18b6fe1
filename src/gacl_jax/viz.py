"""Figures and videos: difficulty and learning curves, task snapshots, rollout videos.

Everything here runs on the host with matplotlib (Agg) and Pillow; nothing is jitted.
"""
from __future__ import annotations

import pathlib
from typing import Callable, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average over `window` points (shorter at the start), of the finite ones
    among them: a NaN (a metric's "no such slot this step") is left out rather than spread over
    the rest of the curve; NaN where the window holds no finite point."""
    y = np.asarray(y, float)
    if window <= 1 or y.size == 0:
        return y
    finite = np.isfinite(y)
    total = np.cumsum(np.insert(np.where(finite, y, 0.0), 0, 0.0))
    count = np.cumsum(np.insert(finite, 0, False))
    start = np.maximum(np.arange(1, y.size + 1) - window, 0)
    n = count[1:] - count[start]
    return np.where(n > 0, (total[1:] - total[start]) / np.maximum(n, 1), np.nan)


def save_figure(fig, path, dpi: int = 120) -> pathlib.Path:
    """Save `fig` to `path` and close it. A PNG is stored with a palette of 256 colours (median
    cut, no dithering; `palette_png`): matplotlib's line figures use few colours, so it looks
    the same in fewer bytes, which matters because figures are committed beside the data and
    the whole tree must travel to the device under its size limit (RESULTS.md, session 22).
    Other formats are saved as matplotlib writes them."""
    path = pathlib.Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    if path.suffix.lower() == ".png":
        palette_png(path)
    return path


def palette_png(path) -> pathlib.Path:
    """Rewrite the PNG at `path` in place with a 256-colour palette (what `save_figure` does)."""
    from PIL import Image

    path = pathlib.Path(path)
    with Image.open(path) as image:
        palette = image.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT,
                                                dither=Image.Dither.NONE)
    palette.save(path, "PNG", optimize=True)
    return path


def curve_panel(ax, curves: Mapping[str, tuple[np.ndarray, np.ndarray]], ylabel: str, window: int = 1) -> None:
    """One line per name: curves[name] = (x [n], y [seeds, n] or [n]); a band of +-1 std over seeds."""
    colours = plt.get_cmap("tab10").colors
    for i, (name, (x, y)) in enumerate(curves.items()):
        y = np.atleast_2d(np.asarray(y, float))
        ys = np.stack([smooth(row, window) for row in y])
        mean = np.nanmean(ys, 0)
        # ten colours, then the same colours dashed, dotted, ...: every curve of a dozen methods differs
        style = ("-", "--", ":", "-.")[(i // len(colours)) % 4]
        (line,) = ax.plot(x, mean, label=name, color=colours[i % len(colours)], linestyle=style)
        if ys.shape[0] > 1:
            std = np.nanstd(ys, 0)
            ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)


def curves_figure(panels: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]], ylabel: str, path,
                  xlabel: str = "student env steps", window: int = 1) -> pathlib.Path:
    """One panel per key of `panels` (e.g. per env), each a `curve_panel`; saved to `path`."""
    rows = max((len(curves) + 1) // 2 for curves in panels.values())  # legend rows below each panel
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4 + 0.2 * rows), squeeze=False)
    for ax, (title, curves) in zip(axes[0], panels.items()):
        curve_panel(ax, curves, ylabel, window)
        ax.set_title(title)
        ax.set_xlabel(xlabel)
        ax.legend(fontsize=8, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.14), frameon=False)
    fig.tight_layout()
    return save_figure(fig, path)


def snapshot_figure(snapshots: Sequence[tuple[str, dict]], path, draw_task: Callable) -> pathlib.Path:
    """Tasks the teacher wrote at several points of training, one panel each: snapshots =
    [(label, task fields {name: [k, ...]})], the first task of each drawn by a domain's
    `DomainSpec.draw_task(fig, (rows, cols, index), task) -> axes`."""
    if draw_task is None:
        raise ValueError("snapshot_figure: this domain draws no tasks (its DomainSpec has no draw_task)")
    n = len(snapshots)
    fig = plt.figure(figsize=(3.2 * n, 3.4))
    for i, (label, task) in enumerate(snapshots):
        ax = draw_task(fig, (1, n, i + 1), {name: np.asarray(x)[0] for name, x in task.items()})
        ax.set_title(label, fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)


def save_video(frames: np.ndarray, path, fps: int = 10) -> pathlib.Path:
    """frames uint8 [n, H, W, 3] -> an animated GIF at `path` (Pillow; plays everywhere)."""
    from PIL import Image

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] == 0:
        raise ValueError(f"frames must be uint8 [n>0, H, W, 3], got shape {frames.shape}")
    images = [Image.fromarray(f.astype(np.uint8)) for f in frames]
    path = pathlib.Path(path)
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path
