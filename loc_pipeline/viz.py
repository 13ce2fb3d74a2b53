"""Figures to see what each matcher keeps and where localization fails; every plot function returns a Figure.

Figures are built on matplotlib's Agg canvas directly (no pyplot state), so they render the same in a script,
a test or a notebook. ``save_plots(outputs_dir)`` writes a run's standard figures as PNG next to its results
(the CLI's ``--plots``). The helpers below the plots (pairs with ground truth, LeCoT's stages, 2D-3D inliers,
training logs) are what the notebooks in ``notebooks/`` call, so that the notebooks hold no logic.
"""
from __future__ import annotations

import csv
import functools
import io
import json
import logging
import os
import shlex
import struct
import textwrap
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection
from matplotlib.colors import LogNorm, Normalize
from matplotlib.colors import to_rgba as matplotlib_colour
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

logger = logging.getLogger("loc_pipeline")

KEPT_COLOUR = "#1a9850"
PRUNED_COLOUR = "#bdbdbd"
INLIER_COLOUR = "#1a9850"
OUTLIER_COLOUR = "#d73027"
RUN_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")
CONDITION_STYLES = ("-", "--", ":", "-.")
GT_INLIER_PX = 4.0
PLOT_FILES = {"cumulative": "plot_cumulative_errors.png", "thresholds": "plot_thresholds.png",
              "gallery": "plot_worst_queries.png"}


# --------------------------------------------------------------------------------------------------- basics
def new_figure(width: float, height: float) -> Figure:
    """A Figure on its own Agg canvas (no pyplot registry, nothing to close)."""
    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


@functools.lru_cache(maxsize=1)
def zlib_works() -> bool:
    """Whether zlib can compress in this process, tried in a forked child.

    pycolmap's wheel carries its own zlib: imported before Python's zlib module, it takes over the system
    libz's internal calls and ``deflateEnd`` then aborts the process (``free(): invalid pointer``).
    """
    if not hasattr(os, "fork"):
        return True
    pid = os.fork()
    if pid == 0:
        try:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 2)
            c = zlib.compressobj()
            data = c.compress(b"zlib" * 4096) + c.flush()
            del c
            zlib.decompress(data)
            os._exit(0)
        except BaseException:
            os._exit(1)
    _, status = os.waitpid(pid, 0)
    return os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_uncompressed(rgb: np.ndarray) -> bytes:
    """An RGB uint8 image as a PNG whose deflate stream has only stored blocks (no zlib compressor needed)."""
    rgb = np.ascontiguousarray(rgb[..., :3], dtype=np.uint8)
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, 3 * w)], 1).tobytes()
    stream = bytearray(b"\x78\x01")
    step = 65535
    for i in range(0, max(len(raw), 1), step):
        block = raw[i:i + step]
        stream += bytes([1 if i + step >= len(raw) else 0]) + struct.pack("<HH", len(block), len(block) ^ 0xFFFF)
        stream += block
    stream += struct.pack(">I", zlib.adler32(raw) & 0xFFFFFFFF)
    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", header) + _png_chunk(b"IDAT", bytes(stream))
            + _png_chunk(b"IEND", b""))


def figure_png(fig: Figure, dpi: int = 100) -> bytes:
    """PNG bytes of a figure; uncompressed when zlib is unusable in this process (see ``zlib_works``)."""
    if zlib_works():
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi)
        return buf.getvalue()
    fig.set_dpi(dpi)
    fig.canvas.draw()
    return png_uncompressed(np.asarray(fig.canvas.buffer_rgba()))


def save_figure(fig: Figure, path: Path, dpi: int = 100) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(figure_png(fig, dpi))
    return path


def show(fig: Figure, dpi: int = 80) -> None:
    """Display a figure in a notebook as a PNG output, whatever matplotlib backend the kernel uses."""
    from IPython.display import Image, display
    display(Image(figure_png(fig, dpi)))


def read_image(path: Path) -> np.ndarray:
    """RGB uint8 image; raises FileNotFoundError naming the file."""
    import cv2
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"{path}: cannot read image")
    return image[:, :, ::-1].copy()


def _as_rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    return np.repeat(image[..., None], 3, -1) if image.ndim == 2 else image


def _side_by_side(image0: np.ndarray, image1: np.ndarray, gap: int = 10) -> tuple[np.ndarray, float]:
    a, b = _as_rgb(image0), _as_rgb(image1)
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


# --------------------------------------------------------------------------------------------------- matches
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
    image = _as_rgb(image)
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


# --------------------------------------------------------------------------------------------------- tables
def plot_table(columns: Sequence[str], rows: Sequence[Sequence], *, title: str, note: str | None = None,
               shade: Sequence[Sequence[float | None]] | None = None) -> Figure:
    """A table rendered as a figure; ``shade`` (0-1 per cell, None = white) tints cells green."""
    rows = [[c if isinstance(c, str) else f"{c:g}" if isinstance(c, (int, float)) else str(c) for c in r]
            for r in rows]
    width = min(18.0, max(6.0, 0.09 * sum(max(len(str(c)) for c in col) + 4 for col in zip(columns, *rows))))
    note = textwrap.fill(note, int(width * 15)) if note else None
    fig = new_figure(width, 0.75 + 0.3 * (max(len(rows), 1) + 1) + (0.2 * (note.count("\n") + 1) if note else 0))
    ax = fig.add_subplot()
    ax.set_axis_off()
    colours = None
    if shade is not None:
        cmap = colormaps["Greens"]
        colours = [["white" if s is None or not np.isfinite(s) else cmap(0.1 + 0.6 * float(np.clip(s, 0, 1)))
                    for s in r] for r in shade]
    table = ax.table(cellText=rows or [["—"] * len(columns)], colLabels=list(columns), bbox=[0, 0, 1, 1],
                     cellLoc="center", cellColours=colours if rows else None)
    table.auto_set_font_size(False)
    table.set_fontsize(9)
    for (r, _), cell in table.get_celld().items():
        if r == 0:
            cell.set_text_props(weight="bold")
            cell.set_facecolor("#e8e8e8")
    ax.set_title(title)
    if note:
        fig.supxlabel(note, fontsize=8, color="#555555", x=0.01, ha="left")
    return fig


def plot_threshold_table(summaries: Mapping[str, Mapping[str, dict]], thresholds: Sequence[Sequence[float]], *,
                         title: str = "Localization recall at each threshold") -> Figure:
    """Recall (%) per (matcher, condition) row and (metres, degrees) threshold column, as evaluate.summarize."""
    from .evaluate import format_threshold
    columns = ["run", "condition"] + [format_threshold(t) for t in thresholds] + [
        "localized", "median e_t (m)", "median e_R (°)"]
    rows, shade = [], []
    for run, summary in summaries.items():
        for cond, s in sorted(summary.items(), key=lambda kv: (kv[0] == "all", kv[0])):
            rows.append([run, cond] + [f"{r:.1f}" for r in s["recall"]] +
                        [f"{s['num_localized']}/{s['num_queries']}", f"{s['median_t']:.3f}", f"{s['median_R']:.2f}"])
            shade.append([None, None] + [r / 100 for r in s["recall"]] + [None, None, None])
    return plot_table(columns, rows, title=title, shade=shade,
                      note="recall: % of queries within both the translation (m) and rotation (°) threshold; "
                           "failed queries count as outside")


def plot_pose_eval_table(results: Sequence[tuple[str, dict]], num_pairs: int, *,
                         title: str = "Relative-pose evaluation (OANet protocol)") -> Figure:
    """The table of ``matchers.training.evaluate``: P/R/F and mAP5°/mAP20° with and without RANSAC, in %."""
    keys = ("precision", "recall", "fscore", "mAP5_ransac", "mAP20_ransac", "mAP5_noransac", "mAP20_noransac")
    columns = ["method", "precision (%)", "recall (%)", "F-score (%)", "mAP5° RANSAC (%)", "mAP20° RANSAC (%)",
               "mAP5° no RANSAC (%)", "mAP20° no RANSAC (%)"]
    rows = [[name] + [f"{100 * s[k]:.2f}" if k in s else "—" for k in keys] for name, s in results]
    shade = [[None] + [s.get(k) for k in keys] for _, s in results]
    return plot_table(columns, rows, title=title, shade=shade,
                      note=f"{num_pairs} pairs; GT inlier: symmetric epipolar distance < 1e-4 (normalized)")


# --------------------------------------------------------------------------------------------------- curves
def plot_cumulative_errors(errors: Mapping[str, Mapping[str, np.ndarray]],
                           thresholds: Sequence[Sequence[float]] | None = None, *,
                           title: str = "Cumulative pose errors") -> Figure:
    """Share of queries (%) below each translation (m) and rotation (°) error, colour per run, line per condition.

    ``errors[run][condition]`` is (N, 2) [e_t in metres, e_R in degrees]; failed queries (inf) stay in the
    denominator, so a curve tops out at the localized share. ``thresholds`` are drawn as dotted lines.
    """
    fig = new_figure(12, 4.8)
    ax_t, ax_r = fig.subplots(1, 2)
    conditions = sorted({c for per in errors.values() for c in per}, key=lambda c: (c == "all", c))
    finite = np.concatenate([np.asarray(e, np.float64).reshape(-1, 2) for per in errors.values()
                             for e in per.values()] or [np.zeros((0, 2))])
    finite = finite[np.all(np.isfinite(finite), 1)]
    for col, (ax, unit) in enumerate(((ax_t, "m"), (ax_r, "°"))):
        vals = finite[:, col][finite[:, col] > 0]
        lo = max(float(np.min(vals)) * 0.8, 1e-4) if len(vals) else 1e-3
        hi = max(float(np.max(vals)) * 1.25, lo * 100) if len(vals) else 10.0
        if thresholds:
            lo = min(lo, min(t[col] for t in thresholds) * 0.5)
            hi = max(hi, max(t[col] for t in thresholds) * 2)
        for r, (run, per) in enumerate(errors.items()):
            for cond, e in per.items():
                e = np.asarray(e, np.float64).reshape(-1, 2)
                x = np.sort(np.clip(e[:, col], lo, None))
                n = len(x)
                ok = np.isfinite(x)
                xs = np.concatenate([[lo], x[ok], [hi]])
                ys = 100.0 * np.concatenate([[0], np.arange(1, ok.sum() + 1), [ok.sum()]]) / max(n, 1)
                ax.step(xs, ys, where="post", color=RUN_COLOURS[r % len(RUN_COLOURS)],
                        linestyle=CONDITION_STYLES[conditions.index(cond) % len(CONDITION_STYLES)],
                        label=f"{run} · {cond} ({int(ok.sum())}/{n} localized)")
        for t in thresholds or ():
            ax.axvline(t[col], color="#777777", linestyle=":", linewidth=0.8)
        ax.set_xscale("log")
        ax.set_xlim(lo, hi)
        ax.set_ylim(0, 102)
        ax.grid(True, which="both", alpha=0.25)
        ax.set_ylabel("queries with a smaller error (%)")
    ax_t.set_xlabel("translation error (m, log scale)")
    ax_r.set_xlabel("rotation error (°, log scale)")
    ax_t.set_title("Camera-centre error")
    ax_r.set_title("Rotation error")
    handles, labels = ax_t.get_legend_handles_labels()
    if thresholds:
        handles.append(Line2D([], [], color="#777777", linestyle=":", linewidth=0.8))
        labels.append("thresholds")
    if handles:
        ax_r.legend(handles, labels, loc="lower right", fontsize=8, framealpha=0.85)
    fig.suptitle(title)
    return fig


def read_training_log(path: Path) -> dict[str, np.ndarray]:
    """Columns of a ``matchers.training.train`` log.csv as float arrays (NaN where a row has no value)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: empty training log")
    return {k: np.array([float(r[k]) if r.get(k) not in (None, "") else np.nan for r in rows])
            for k in rows[0]}


def plot_training_curves(log: Path | Mapping[str, np.ndarray], *, title: str = "Training") -> Figure:
    """Training loss terms (left) and validation P/R/F, mAP5°, mAP20° in % (right) against the iteration."""
    log = read_training_log(log) if not isinstance(log, Mapping) else log
    fig = new_figure(12, 4.5)
    ax_l, ax_v = fig.subplots(1, 2, sharex=True)
    it = log["iteration"]
    train = np.isfinite(log.get("loss", np.full(len(it), np.nan)))
    for key, style in (("loss", "-"), ("cls", "--"), ("geo", ":")):
        if key in log and np.isfinite(log[key][train]).any() and (key == "loss" or np.nanmax(log[key][train]) > 0):
            ax_l.plot(it[train], log[key][train], style, marker="." if train.sum() < 30 else None,
                      label={"loss": "total loss", "cls": "classification term", "geo": "geometric term"}[key])
    ax_l.set_xlabel("iteration")
    ax_l.set_ylabel("training loss (unitless)")
    ax_l.set_title("Training loss")
    ax_l.grid(True, alpha=0.25)
    if ax_l.get_legend_handles_labels()[0]:
        ax_l.legend(fontsize=8)
    val = np.isfinite(log.get("val_mAP20", np.full(len(it), np.nan)))
    names = {"val_mAP5": "mAP5° (no RANSAC)", "val_mAP20": "mAP20° (no RANSAC)", "val_precision": "precision",
             "val_recall": "recall", "val_fscore": "F-score"}
    for key, label in names.items():
        if key in log and val.any():
            ax_v.plot(it[val], 100 * log[key][val], marker="o", markersize=3, label=label)
    if not val.any():
        ax_v.text(0.5, 0.5, "no validation rows in this log", ha="center", va="center", transform=ax_v.transAxes)
    ax_v.set_xlabel("iteration")
    ax_v.tick_params(labelbottom=True)
    ax_v.set_ylabel("validation metric (%)")
    ax_v.set_title("Validation")
    ax_v.set_ylim(0, 100)
    ax_v.grid(True, alpha=0.25)
    if val.any():
        ax_v.legend(fontsize=8)
    fig.suptitle(title)
    return fig


# --------------------------------------------------------------------------------------------------- runs
@dataclass
class RunSplit:
    """Where one split of a run keeps its files (absolute paths); ``queries`` maps names to cameras."""

    name: str
    features: Path
    pairs_loc: Path
    matches_loc: Path
    sfm: Path
    results: Path
    log: Path
    errors: Path
    image_dir: Path | None = None
    queries: dict = field(default_factory=dict)
    warning: str | None = None


@dataclass
class Run:
    """A localization run read from its manifest.json."""

    path: Path
    manifest: dict
    label: str
    splits: list[RunSplit]
    thresholds: list[tuple[float, float]]

    @property
    def summaries(self) -> dict[str, dict]:
        return self.manifest.get("evaluation", {}).get("summary", {})


def _resolve(value: str | None, run_dir: Path) -> Path | None:
    """A manifest path, absolute or relative to the folder the CLI ran in (an ancestor of the run)."""
    if value is None:
        return None
    p = Path(value)
    if p.is_absolute() or p.exists():
        return p.resolve() if p.exists() else p
    for base in (run_dir, *run_dir.parents):
        if (base / p).exists():
            return (base / p).resolve()
    return run_dir / p.name


def _guess_data_dir(manifest: dict, run_dir: Path) -> Path | None:
    command = manifest.get("command", "")
    try:
        argv = shlex.split(command)
    except ValueError:
        argv = []
    if "--data-dir" in argv[:-1]:
        return _resolve(argv[argv.index("--data-dir") + 1], run_dir)
    from .datasets import DEFAULT_DATA_DIRS
    default = DEFAULT_DATA_DIRS.get(manifest.get("dataset", ""))
    return _resolve(default, run_dir) if default else None


def _split_queries(manifest_value, data_dir: Path | None, run_dir: Path) -> dict:
    from .io import read_query_list
    if manifest_value:
        path = _resolve(manifest_value, run_dir)
        if path is not None and path.exists():
            return dict(read_query_list(path))
    if data_dir is not None and (data_dir / "queries").exists():
        from .datasets.layout import read_queries
        return dict(read_queries(data_dir)[0])
    return {}


def load_run(path: Path, image_dir: Path | None = None, data_dir: Path | None = None) -> Run:
    """Read a run folder (or its manifest.json); one RunSplit per split of a multi-split run.

    Query images and intrinsics (for the 2D-3D inliers) come from the manifest's ``image_dir`` and ``queries``
    when it has them, else from ``image_dir`` / ``data_dir`` (Aachen-like layout), else the dataset's default
    folder or the ``--data-dir`` of the recorded command.
    """
    path = Path(path)
    manifest_path = path if path.suffix == ".json" else path / "manifest.json"
    if not manifest_path.exists():
        raise FileNotFoundError(f"{manifest_path}: no manifest (run python -m loc_pipeline.localize first)")
    manifest = json.loads(manifest_path.read_text())
    run_dir = manifest_path.parent.resolve()
    data_dir = Path(data_dir) if data_dir else _guess_data_dir(manifest, run_dir)
    results = manifest["results"]
    split_names = list(results) if isinstance(results, dict) else [next(iter(manifest.get("evaluation", {})
                                                                            .get("summary", {"": 0})))]

    def field_of(key, split):
        value = manifest.get(key)
        return value.get(split) if isinstance(value, dict) else value

    splits = []
    for name in split_names:
        res = _resolve(field_of("results", name), run_dir)
        if res is None:
            raise FileNotFoundError(f"{manifest_path}: no results path for split '{name}'")
        img = field_of("image_dir", name)
        img = _resolve(img, run_dir) if img else (Path(image_dir) if image_dir else
                                                  data_dir / "images_upright" if data_dir else None)
        splits.append(RunSplit(
            name=name, features=_resolve(field_of("features", name), run_dir),
            pairs_loc=_resolve(field_of("pairs_loc", name), run_dir),
            matches_loc=_resolve(field_of("matches_loc", name), run_dir),
            sfm=_resolve(field_of("sfm", name), run_dir),
            results=res, log=_resolve(field_of("log", name), run_dir), errors=res.parent / "errors.csv",
            image_dir=img if img is not None and img.exists() else None,
            queries=_split_queries(field_of("queries", name), data_dir, run_dir), warning=field_of("warning", name)))
    thresholds = [tuple(t) for t in manifest.get("evaluation", {}).get("thresholds", [])]
    matcher = manifest.get("config", {}).get("matcher", {}).get("name", run_dir.name)
    return Run(path=run_dir, manifest=manifest, label=matcher, splits=splits, thresholds=thresholds)


def read_errors(path: Path) -> dict[str, tuple[str, float, float]]:
    """errors.csv as ``{name: (condition, e_t in m, e_R in degrees)}``."""
    with open(path, newline="") as f:
        return {r["name"]: (r["condition"], float(r["error_t_m"]), float(r["error_R_deg"]))
                for r in csv.DictReader(f)}


def run_errors(run: Run, with_all: bool = True) -> dict[str, np.ndarray]:
    """(N, 2) errors per condition over every split of a run (plus 'all' when there are several conditions)."""
    per: dict[str, list] = {}
    for split in run.splits:
        if split.errors.exists():
            for cond, et, er in read_errors(split.errors).values():
                per.setdefault(cond, []).append((et, er))
    out = {c: np.array(v, np.float64).reshape(-1, 2) for c, v in sorted(per.items())}
    if with_all and len(out) > 1:
        out["all"] = np.concatenate(list(out.values()))
    return out


def run_summaries(runs: Sequence[Run]) -> dict[str, dict]:
    """``{row label: {condition: summary}}`` of several runs, one row group per (run, split)."""
    out = {}
    for run in runs:
        for split, summary in run.summaries.items():
            out[run.label if len(run.summaries) == 1 else f"{run.label} · {split}"] = summary
    return out


def worst_queries(run: Run, k: int = 6) -> list[tuple[RunSplit, str]]:
    """The ``k`` queries with the largest errors (failed first), else the fewest inliers when there is no GT."""
    scored = []
    for split in run.splits:
        if split.errors.exists():
            for name, (_, et, er) in read_errors(split.errors).items():
                scored.append(((not np.isfinite(et), er / 10 + et, 0), split, name))
        elif split.log is not None and split.log.exists():
            from .localization import read_log
            for name, row in read_log(split.results).items():
                scored.append(((row["success"] == "0", -int(row["num_inliers"]), 0), split, name))
    scored.sort(key=lambda s: s[0], reverse=True)
    return [(split, name) for _, split, name in scored[:k]]


# --------------------------------------------------------------------------------------------------- 2D-3D
@dataclass
class QueryInliers:
    """A query's 2D-3D matches (hloc pixel convention) and which are inliers of its estimated pose."""

    name: str
    image: np.ndarray | None
    points2D: np.ndarray
    inliers: np.ndarray
    success: bool
    condition: str | None = None
    error_t: float | None = None
    error_R: float | None = None
    num_keypoints: int = 0


def query_inliers(split: RunSplit, query: str, ransac_max_error: float = 12.0) -> QueryInliers:
    """Recompute a query's 2D-3D matches from the run's files and mark those its estimated pose explains.

    A match is an inlier when it reprojects within ``ransac_max_error`` px under the pose in results.txt
    (the localization's RANSAC threshold), so the drawn inliers are those of the pose that was evaluated.
    A split whose triangulation failed (no sfm in the manifest) has no 2D-3D matches.
    """
    import pycolmap
    from .io import get_keypoints, open_h5, parse_retrieval, read_poses
    from .localization import correspondences_2d3d
    kp = get_keypoints(split.features, query)
    idx, ids = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if split.sfm is not None and split.sfm.exists() and split.matches_loc is not None:
        rec = pycolmap.Reconstruction(str(split.sfm))
        name_to_id = {im.name: i for i, im in rec.images.items()}
        retrieval = parse_retrieval(split.pairs_loc)
        db_ids = [name_to_id[n] for n in retrieval.get(query, []) if n in name_to_id]
        with open_h5(split.matches_loc) as f:
            idx, ids = correspondences_2d3d(rec, f, query, db_ids)
    poses = {n.split("/")[-1]: p for n, p in read_poses(split.results).items()} if split.results.exists() else {}
    pose = poses.get(query.split("/")[-1])
    inliers = np.zeros(len(idx), bool)
    camera = split.queries.get(query)
    if pose is not None and camera is not None and len(idx):
        xyz = np.array([rec.points3D[j].xyz for j in ids], np.float64)
        cam = xyz @ pose.rotation.matrix().T + pose.translation
        front = cam[:, 2] > 1e-6
        proj = np.full((len(idx), 2), np.inf)
        if front.any():
            proj[front] = camera.img_from_cam(cam[front])
        err = np.linalg.norm(proj - (kp[idx] + 0.5), axis=1)
        inliers = front & (err <= ransac_max_error)
    elif pose is not None:
        warnings.warn(f"{query}: no intrinsics for this query, cannot tell inliers from outliers")
    image = None
    if split.image_dir is not None and (split.image_dir / query).exists():
        image = read_image(split.image_dir / query)
    err_row = read_errors(split.errors).get(query) if split.errors.exists() else None
    return QueryInliers(name=query, image=image, points2D=kp[idx] if len(idx) else np.zeros((0, 2)),
                        inliers=inliers, success=pose is not None, condition=err_row[0] if err_row else None,
                        error_t=err_row[1] if err_row else None, error_R=err_row[2] if err_row else None,
                        num_keypoints=len(kp))


def plot_query_gallery(items: Sequence[QueryInliers], *, ncols: int = 3,
                       title: str = "Queries with their 2D-3D matches", note: str | None = None) -> Figure:
    """One panel per query: 2D-3D inliers of the estimated pose in green, the other 2D-3D matches in red."""
    ncols = max(1, min(ncols, len(items)))
    nrows = max(1, -(-len(items) // ncols))
    fig = new_figure(4.6 * ncols, 3.9 * nrows + 0.4)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax in axes[len(items):]:
        ax.set_axis_off()
    for ax, q in zip(axes, items):
        if q.image is not None:
            ax.imshow(_as_rgb(q.image))
        else:
            ax.set_facecolor("#f0f0f0")
            ax.text(0.5, 0.5, "image not found", transform=ax.transAxes, ha="center", va="center")
            ax.invert_yaxis()
        pts, inl = np.asarray(q.points2D).reshape(-1, 2), np.asarray(q.inliers, bool)
        ax.scatter(pts[~inl, 0], pts[~inl, 1], s=16, c=OUTLIER_COLOUR, edgecolors="white", linewidths=0.4,
                   marker="X", label=f"2D-3D outliers ({int((~inl).sum())})")
        ax.scatter(pts[inl, 0], pts[inl, 1], s=14, c=INLIER_COLOUR, edgecolors="white", linewidths=0.4,
                   label=f"2D-3D inliers ({int(inl.sum())})")
        ax.set_xticks([])
        ax.set_yticks([])
        if q.error_t is None:
            status = "localized" if q.success else "FAILED"
        elif not np.isfinite(q.error_t):
            status = "FAILED (no pose)"
        else:
            status = f"e_t {q.error_t:.2f} m, e_R {q.error_R:.2f}°"
        cond = f"[{q.condition}] " if q.condition else ""
        ax.set_title(f"{cond}{q.name.split('/')[-1]}\n{status}", fontsize=9,
                     color="black" if q.success else OUTLIER_COLOUR)
        ax.legend(loc="lower left", fontsize=7, framealpha=0.85, markerscale=2)
    fig.suptitle(title)
    if note:
        fig.supxlabel(textwrap.fill(note, int(25 * ncols)), fontsize=8, color=OUTLIER_COLOUR)
    return fig


# --------------------------------------------------------------------------------------------------- save_plots
def save_plots(outputs_dir: Path, num_queries: int = 6, data_dir: Path | None = None,
               image_dir: Path | None = None) -> list[Path]:
    """Write the standard figures of a run (manifest.json in ``outputs_dir``) as PNG next to its results.

    Cumulative error curves and the threshold table need the run's evaluation (ground truth); the gallery of the
    worst queries needs the query images and intrinsics (see ``load_run``). Figures that cannot be made are
    skipped with a log line.
    """
    outputs_dir = Path(outputs_dir)
    run = load_run(outputs_dir, image_dir=image_dir, data_dir=data_dir)
    written = []
    errors = run_errors(run)
    if errors:
        dataset = run.manifest.get("dataset", "")
        fig = plot_cumulative_errors({run.label: errors}, run.thresholds,
                                     title=f"Cumulative pose errors · {dataset} · {run.label}")
        written.append(save_figure(fig, outputs_dir / PLOT_FILES["cumulative"]))
    else:
        logger.info("plots: no errors.csv (no ground truth): skipping the cumulative error curves")
    if run.summaries:
        fig = plot_threshold_table(run_summaries([run]), run.thresholds,
                                   title=f"Localization recall · {run.manifest.get('dataset', '')} · {run.label}")
        written.append(save_figure(fig, outputs_dir / PLOT_FILES["thresholds"]))
    picks = worst_queries(run, num_queries)
    if picks and all(s.image_dir is not None and s.queries for s, _ in picks):
        max_error = run.manifest.get("config", {}).get("localization", {}).get("ransac_max_error", 12.0)
        items = [query_inliers(split, name, max_error) for split, name in picks]
        kind = "largest pose errors" if any(s.errors.exists() for s, _ in picks) else "fewest inliers"
        warnings_ = sorted({s.warning for s, _ in picks if s.warning})
        fig = plot_query_gallery(items, title=f"{len(items)} queries with the {kind} · {run.label} · "
                                              "2D-3D inliers of the estimated pose",
                                 note="; ".join(warnings_) if warnings_ else None)
        written.append(save_figure(fig, outputs_dir / PLOT_FILES["gallery"]))
    elif picks:
        logger.info("plots: query images or intrinsics not found: skipping the query gallery")
    return written


# --------------------------------------------------------------------------------------------------- pairs
@dataclass
class PairData:
    """Two images, their features (hloc convention) and, where known, intrinsics (COLMAP) and GT poses."""

    names: tuple[str, str]
    images: tuple[np.ndarray, np.ndarray]
    features: tuple[dict, dict]
    K: tuple[np.ndarray | None, np.ndarray | None]
    poses: tuple[object | None, object | None]

    @property
    def keypoints(self) -> tuple[np.ndarray, np.ndarray]:
        return (self.features[0]["keypoints"][0].numpy().astype(np.float64),
                self.features[1]["keypoints"][0].numpy().astype(np.float64))

    @property
    def has_gt(self) -> bool:
        return all(p is not None for p in self.poses) and all(k is not None for k in self.K)


def split_cameras(split) -> dict[str, tuple[np.ndarray, object | None]]:
    """``{image: (K, cam_from_world or None)}`` for the database (reference model) and the queries (GT)."""
    import pycolmap
    rec = pycolmap.Reconstruction(str(split.reference_model))
    out = {im.name: (rec.cameras[im.camera_id].calibration_matrix(), im.cam_from_world())
           for im in rec.images.values()}
    gt = {n.split("/")[-1]: p for n, p in (split.gt or {}).items()}
    for name, cam in split.queries:
        out[name] = (cam.calibration_matrix(), gt.get(name.split("/")[-1]))
    return out


def load_pair(split, name0: str, name1: str, features: Path) -> PairData:
    """A pair of a dataset split with features read from ``features`` (extract them first)."""
    from .match import FeatureCache
    cams = split_cameras(split)
    cache = FeatureCache(features)
    try:
        feats = (cache(name0), cache(name1))
    finally:
        cache.close()
    return PairData(names=(name0, name1),
                    images=(read_image(split.image_dir / name0), read_image(split.image_dir / name1)),
                    features=feats, K=(cams.get(name0, (None,))[0], cams.get(name1, (None,))[0]),
                    poses=(cams.get(name0, (None, None))[1], cams.get(name1, (None, None))[1]))


def epipolar_error_px(kp0: np.ndarray, kp1: np.ndarray, K0: np.ndarray, K1: np.ndarray, pose0, pose1) -> np.ndarray:
    """Symmetric epipolar distance (px, the larger of the two point-to-line distances) under the GT poses.

    ``kp0``/``kp1`` are (M, 2) matched keypoints in hloc's convention, ``K`` in COLMAP's, poses cam_from_world;
    the same measure the triangulation stage thresholds (``max_epipolar_error``).
    """
    rel = pose1 * pose0.inverse()
    t = np.asarray(rel.translation, np.float64)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(K1).T @ tx @ rel.rotation.matrix() @ np.linalg.inv(K0)
    x0 = np.concatenate([np.asarray(kp0, np.float64).reshape(-1, 2) + 0.5, np.ones((len(kp0), 1))], 1)
    x1 = np.concatenate([np.asarray(kp1, np.float64).reshape(-1, 2) + 0.5, np.ones((len(kp1), 1))], 1)
    l1 = x0 @ F.T
    l0 = x1 @ F
    num = np.abs(np.sum(x1 * l1, 1))
    d1 = num / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)
    d0 = num / np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12)
    return np.maximum(d0, d1)


def pair_inputs(pair: PairData) -> dict:
    from .match import pair_inputs as build
    return build(pair.features[0], pair.features[1], pair.K[0], pair.K[1])


def candidates(pair: PairData) -> np.ndarray:
    """Every 1-NN match of the pair: (N0, 2) [index in image 0, index in image 1]."""
    return nn_candidates(pair)[0]


def nn_candidates(pair: PairData) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
    """Every 1-NN match (as ``candidates``), with Lowe's ratio and the mutual flag of each, as the pruners see them."""
    from matchers.pruner import candidates as nn_search
    nn, ratio, mutual = nn_search(pair.features[0]["descriptors"], pair.features[1]["descriptors"])
    nn = nn[0].numpy()
    return np.stack([np.arange(len(nn)), nn], 1), ratio, mutual


def matcher_conf(name: str, conf: Mapping | None = None) -> dict:
    """A matcher conf using the bundled weights of a pruner when present, else ``weights: random`` + a warning."""
    from matchers.pruner import WEIGHTS_DIR
    conf = dict(conf or {})
    if name in ("lecot", "oanet", "cne") and "weights" not in conf:
        if (WEIGHTS_DIR / f"{name}.pth").exists():
            conf["weights"] = "bundled"
        else:
            warnings.warn(f"{name}: no bundled weights at {WEIGHTS_DIR / (name + '.pth')}; running UNTRAINED "
                          "(weights: random) — what it keeps below is meaningless", stacklevel=2)
            conf["weights"] = "random"
    return conf


def run_matcher(name: str, pair: PairData, conf: Mapping | None = None) -> dict:
    """Run a registered matcher on the pair.

    Returns ``matches`` (M, 2), ``scores`` (M,), ``scores0`` (N0,), ``kept`` (which 1-NN candidates it kept),
    ``weights`` ('bundled', 'random', a path or None) and the ``model``.
    """
    import matchers
    import torch
    model = matchers.get(name)(matcher_conf(name, conf)).eval()
    with torch.no_grad():
        pred = model(pair_inputs(pair))
    m0 = pred["matches0"][0].numpy()
    s0 = pred["matching_scores0"][0].numpy()
    idx = np.nonzero(m0 > -1)[0]
    cand = candidates(pair)
    return {"matches": np.stack([idx, m0[idx]], 1), "scores": s0[idx], "scores0": s0, "model": model,
            "kept": m0[cand[:, 0]] == cand[:, 1], "weights": model.conf.get("weights")}


def lecot_stages(model, pair: PairData) -> dict:
    """LeCoT's survivors over the 1-NN matches: ``masks`` for its candidates (N), N/2, N/4 and the final inliers.

    Feeds the net exactly what ``matchers.lecot`` does with the model's conf (its candidates, coordinates
    normalized with K when known), so the last mask equals the matcher's ``matches0``. ``residuals`` are over
    the candidates; a set below the net's minimum is passed on whole or dropped, as ``small_input`` says.
    """
    import torch
    from matchers.pruner import given_candidates, normalized_coordinates
    data = pair_inputs(pair)
    cand, ratio, mutual = nn_candidates(pair)
    given = np.nonzero(given_candidates(ratio, mutual, model.conf)[0].numpy())[0]
    n_all, n = len(cand), len(given)

    def over_all(local: np.ndarray) -> np.ndarray:
        m = np.zeros(n_all, bool)
        m[given[local]] = True
        return m
    label = ("NN-ratio candidates" if model.conf["ratio_threshold"] else "1-NN candidates") + f": N = {n}"
    if n < model.net.min_points:
        final = over_all(np.arange(n)) if model.conf["small_input"] == "nn" else np.zeros(n_all, bool)
        return {"candidates": cand, "masks": [over_all(np.arange(n)), final], "residuals": np.zeros(n),
                "captions": [label, f"fewer than {model.net.min_points}: small_input {model.conf['small_input']!r}"]}
    x0, _ = normalized_coordinates(data, "0")
    x1, _ = normalized_coordinates(data, "1")
    sel = torch.from_numpy(cand[given])
    xs = torch.cat([x0[0, sel[:, 0]], x1[0, sel[:, 1]]], -1)[None, None]
    with torch.no_grad():
        out = model.net(xs)
    masks = [over_all(idx[0].numpy()) for idx in out["indices"]]
    residuals = out["residuals"][0].numpy()
    final = over_all(np.nonzero(model.decide(out)[0][0].numpy())[0])
    return {"candidates": cand, "masks": [over_all(np.arange(n)), *masks, final], "residuals": residuals,
            "captions": [label, f"after pruning block 1: N/2 = {int(masks[0].sum())}",
                         f"after pruning block 2: N/4 = {int(masks[1].sum())}",
                         f"kept by the {model.conf['decision']} rule on all N: {int(final.sum())}"]}


def precision_recall(kept: np.ndarray, gt_inlier: np.ndarray) -> tuple[float, float]:
    """Precision (share of kept that are GT inliers) and recall (share of GT inliers kept), in [0, 1]."""
    kept, gt_inlier = np.asarray(kept, bool), np.asarray(gt_inlier, bool)
    tp = float(np.sum(kept & gt_inlier))
    return tp / max(float(kept.sum()), 1.0), tp / max(float(gt_inlier.sum()), 1.0)


def pair_precision_recall_table(rows: Sequence[tuple[str, np.ndarray, np.ndarray]], num_gt: int,
                                threshold_px: float = GT_INLIER_PX, *, title: str | None = None) -> Figure:
    """Per matcher (``(name, kept mask over candidates, GT-inlier mask)``): kept, precision, recall, as a table."""
    table = []
    for name, kept, gt in rows:
        p, r = precision_recall(kept, gt)
        table.append([name, str(int(np.sum(kept))), f"{100 * p:.1f}", f"{100 * r:.1f}"])
    return plot_table(["matcher", "kept matches", "precision (%)", "recall (%)"], table,
                      title=title or "What each matcher keeps, against the ground truth",
                      note=f"GT inlier: symmetric epipolar distance < {threshold_px:g} px under the GT poses "
                           f"({num_gt} of the 1-NN candidates); recall is relative to the 1-NN candidates")


def evaluate_pruners(data: Path, models: Sequence[str] = ("lecot", "oanet", "cne"),
                     weights: Mapping[str, Path] | None = None, max_pairs: int | None = None,
                     baselines: bool = True, seed: int = 0,
                     checkpoints: Mapping[str, tuple[str, Path]] | None = None) -> tuple[list[tuple[str, dict]], int]:
    """``matchers.training.evaluate`` as data: ``([(method, summary)], number of pairs)``; missing weights skipped.

    ``checkpoints`` adds rows ``{label: (model name, checkpoint path)}``, e.g. a training run's model_best.pth.
    """
    import cv2
    from matchers.training import evaluate as tev, metrics
    from matchers.training.data import read_pairs
    pairs = read_pairs(data)[:max_pairs] if max_pairs else read_pairs(data)
    results = []
    for name in models:
        path = (weights or {}).get(name) or tev.WEIGHTS_DIR / f"{name}.pth"
        if not Path(path).exists():
            warnings.warn(f"{name}: no weights at {path}; left out of the table", stacklevel=2)
            continue
        cv2.setRNGSeed(seed)
        results.append((name, metrics.summarize(tev.evaluate_model(tev.load_model(name, path), name, pairs))))
    for label, (name, path) in (checkpoints or {}).items():
        cv2.setRNGSeed(seed)
        results.append((label, metrics.summarize(tev.evaluate_model(tev.load_model(name, path), name, pairs))))
    if baselines:
        cv2.setRNGSeed(seed)
        results.append(("NN + RANSAC", metrics.summarize(tev.evaluate_baseline(pairs))))
        cv2.setRNGSeed(seed)
        results.append(("NN-ratio(0.8) + RANSAC", metrics.summarize(tev.evaluate_baseline(pairs, 0.8))))
    return results, len(pairs)


def default_pair(root: Path) -> tuple[str, str]:
    """The first day query of a synthetic scene and the database image it was placed next to (scene.json)."""
    info = json.loads((Path(root) / "scene.json").read_text())
    query = sorted(info["query_overlap"])[0]
    return query, info["query_overlap"][query]["anchor"]


def localize_args(matcher: str, data_dir: Path, outputs: Path, extra: Sequence[str] = ()) -> list[str]:
    """CLI arguments to localize the synthetic scene with ``matcher`` (pruners untrained, with a warning,
    when their bundled weights are missing)."""
    argv = ["--dataset", "synthetic", "--data-dir", str(data_dir), "--outputs", str(outputs), "--matcher", matcher]
    if matcher_conf(matcher).get("weights") == "random":
        argv += ["--set", "matcher.weights=random"]
    return argv + list(extra)
