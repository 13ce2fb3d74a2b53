"""Matches drawn across an image pair, coloured by a value or by kept/pruned, stage by stage; keypoints on one image."""
from __future__ import annotations

from typing import Sequence

import numpy as np
from matplotlib import colormaps
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection
from matplotlib.colors import LogNorm, Normalize
from matplotlib.colors import to_rgba as matplotlib_colour
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from .figures import KEPT_COLOUR, PRUNED_COLOUR, as_rgb, new_figure


def _side_by_side(image0: np.ndarray, image1: np.ndarray, gap: int = 10) -> tuple[np.ndarray, float]:
    a, b = as_rgb(image0), as_rgb(image1)
    h = max(a.shape[0], b.shape[0])
    canvas = np.full((h, a.shape[1] + gap + b.shape[1], 3), 255, dtype=np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a.astype(np.uint8)
    canvas[: b.shape[0], a.shape[1] + gap:] = b.astype(np.uint8)
    return canvas, float(a.shape[1] + gap)


def _norm(values: np.ndarray, log: bool, vmin: float | None, vmax: float | None):
    finite = values[np.isfinite(values)]
    if log:
        positive = finite[finite > 0]
        lo = vmin if vmin is not None else (float(np.min(positive)) if len(positive) else 1e-3)
        hi = vmax if vmax is not None else (float(np.max(positive)) if len(positive) else 1.0)
        return LogNorm(vmin=lo, vmax=max(hi, lo * 10))
    lo = vmin if vmin is not None else (float(np.min(finite)) if len(finite) else 0.0)
    hi = vmax if vmax is not None else (float(np.max(finite)) if len(finite) else 1.0)
    return Normalize(vmin=lo, vmax=hi if hi > lo else lo + 1)


def _subsample(idx: np.ndarray, k: int, seed: int) -> np.ndarray:
    return idx if len(idx) <= k else np.sort(np.random.default_rng(seed).choice(idx, k, replace=False))


def _draw_pair(ax, image0, image1, kp0, kp1, values=None, kept=None, norm=None, cmap="viridis",
               linewidth: float = 0.8, max_lines: int = 300, rng_seed: int = 0) -> list:
    """Both images on one axis with a line per match; returns legend handles.

    At most ``max_lines`` kept and ``max_lines // 2`` pruned lines are drawn (random subsets, said in the legend).
    """
    canvas, dx = _side_by_side(image0, image1)
    ax.imshow(canvas)
    ax.set_axis_off()
    kp0 = np.asarray(kp0, np.float64).reshape(-1, 2)
    kp1 = np.asarray(kp1, np.float64).reshape(-1, 2)
    kept = np.ones(len(kp0), bool) if kept is None else np.asarray(kept, bool)
    segments = np.stack([kp0, kp1 + [dx, 0]], 1)
    pruned = _subsample(np.nonzero(~kept)[0], max_lines // 2, rng_seed)
    chosen = _subsample(np.nonzero(kept)[0], max_lines, rng_seed)
    handles = []
    if len(pruned):
        ax.add_collection(LineCollection(segments[pruned], colors=PRUNED_COLOUR, linewidths=0.4 * linewidth,
                                         alpha=0.6))
    if len(chosen):
        if values is not None:
            v = np.asarray(values, np.float64)[chosen]
            v = np.where(np.isfinite(v), v, norm.vmax)
            colours = colormaps[cmap](norm(np.clip(v, norm.vmin, norm.vmax)))
            sort = np.argsort(-v)
            seg, col = segments[chosen][sort], colours[sort]
        else:
            seg, col = segments[chosen], np.tile(np.array(matplotlib_colour(KEPT_COLOUR)), (len(chosen), 1))
        ax.add_collection(LineCollection(seg, colors=col, linewidths=linewidth, alpha=0.85))
        ends = seg.reshape(-1, 2)
        ax.scatter(ends[:, 0], ends[:, 1], s=4, c=np.repeat(col, 2, 0), linewidths=0)
    n_kept, n_pruned = int(kept.sum()), int((~kept).sum())
    colour = colormaps[cmap](0.15) if values is not None else KEPT_COLOUR
    drawn = f", {len(chosen)} drawn" if len(chosen) < n_kept else ""
    handles.append(Line2D([], [], color=colour, label=(f"kept ({n_kept}{drawn})" if n_pruned else
                                                       f"matches ({n_kept}{drawn})")))
    if n_pruned:
        drawn = f", {len(pruned)} drawn" if len(pruned) < n_pruned else ""
        handles.append(Line2D([], [], color=PRUNED_COLOUR, label=f"pruned ({n_pruned}{drawn})"))
    ax.set_xlim(-0.5, canvas.shape[1] - 0.5)
    ax.set_ylim(canvas.shape[0] - 0.5, -0.5)
    return handles


def _colourbar(fig, axes, norm, cmap, label, mark=None):
    mappable = ScalarMappable(norm=norm, cmap=cmap)
    bar = fig.colorbar(mappable, ax=axes, shrink=0.8, pad=0.01)
    bar.set_label(label)
    if mark is not None:
        bar.ax.axhline(mark, color="black", linewidth=1.5)
        bar.ax.text(-0.15, mark, f"{mark:g}", transform=bar.ax.get_yaxis_transform(), ha="right", va="center",
                    fontsize=8, fontweight="bold")
    return bar


def plot_matches(image0, image1, kp0, kp1, values=None, *, kept=None, value_label: str | None = None,
                 log: bool = False, vmin: float | None = None, vmax: float | None = None, cmap: str = "viridis",
                 title: str = "Matches", names: Sequence[str] | None = None, max_lines: int = 300,
                 mark: float | None = None) -> Figure:
    """Two images side by side with one line per match (``kp0[i]`` ↔ ``kp1[i]``).

    ``values`` colour the lines (GT epipolar error, confidence, ...) with a colourbar labelled ``value_label``
    (give the unit), ``mark`` a value to flag on it (e.g. the inlier threshold); ``kept`` (bool) draws the pruned
    matches thin and grey and colours only the kept ones. At most ``max_lines`` random lines are drawn.
    """
    fig = new_figure(12, 5)
    ax = fig.add_subplot()
    norm = _norm(np.asarray(values, np.float64), log, vmin, vmax) if values is not None else None
    handles = _draw_pair(ax, image0, image1, kp0, kp1, values, kept, norm, cmap, max_lines=max_lines)
    ax.legend(handles=handles, loc="lower left", fontsize=8, framealpha=0.85)
    ax.set_title(title if not names else f"{title}\n{names[0]}  ↔  {names[1]}")
    if values is not None:
        _colourbar(fig, ax, norm, cmap, value_label or "value", mark)
    return fig


def plot_match_stages(image0, image1, kp0, kp1, stages: Sequence[tuple[str, np.ndarray]], values=None, *,
                      value_label: str | None = None, log: bool = False, vmin: float | None = None,
                      vmax: float | None = None, cmap: str = "viridis", title: str = "Pruning stages",
                      max_lines: int = 300, mark: float | None = None) -> Figure:
    """One side-by-side panel per stage (``(caption, kept mask over the candidates)``), shared colourbar."""
    fig = new_figure(12, 4.2 * len(stages))
    axes = fig.subplots(len(stages), 1, squeeze=False)[:, 0]
    norm = _norm(np.asarray(values, np.float64), log, vmin, vmax) if values is not None else None
    for ax, (caption, mask) in zip(axes, stages):
        handles = _draw_pair(ax, image0, image1, kp0, kp1, values, mask, norm, cmap, max_lines=max_lines)
        ax.legend(handles=handles, loc="lower left", fontsize=8, framealpha=0.85)
        ax.set_title(caption, fontsize=10)
    fig.suptitle(title)
    if values is not None:
        _colourbar(fig, list(axes), norm, cmap, value_label or "value", mark)
    return fig


def plot_keypoints(image, kp, values=None, *, value_label: str | None = None, log: bool = False,
                   cmap: str = "viridis", title: str = "Keypoints", label: str = "keypoints",
                   size: float = 6.0) -> Figure:
    """Keypoints on an image, optionally coloured by ``values`` (colourbar labelled ``value_label``)."""
    fig = new_figure(8, 6.5)
    ax = fig.add_subplot()
    image = as_rgb(image)
    ax.imshow(image)
    kp = np.asarray(kp, np.float64).reshape(-1, 2)
    if values is None:
        ax.scatter(kp[:, 0], kp[:, 1], s=size, c=KEPT_COLOUR, label=f"{label} ({len(kp)})", linewidths=0)
        ax.legend(loc="lower left", fontsize=8, framealpha=0.85)
    else:
        norm = _norm(np.asarray(values, np.float64), log, None, None)
        sc = ax.scatter(kp[:, 0], kp[:, 1], s=size, c=np.asarray(values, np.float64), cmap=cmap, norm=norm,
                        linewidths=0, label=f"{label} ({len(kp)})")
        ax.legend(handles=[sc], loc="lower left", fontsize=8, framealpha=0.85)
        fig.colorbar(sc, ax=ax, shrink=0.8).set_label(value_label or "value")
    ax.set_xlim(-0.5, image.shape[1] - 0.5)
    ax.set_ylim(image.shape[0] - 0.5, -0.5)
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    ax.set_title(title)
    return fig
