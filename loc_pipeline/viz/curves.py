"""Curves: cumulative pose errors per run and condition, and training logs (loss, learning rate, validation)."""
from __future__ import annotations

import csv
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from .figures import CONDITION_STYLES, RUN_COLOURS, new_figure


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
