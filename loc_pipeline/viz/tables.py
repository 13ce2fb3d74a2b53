"""Tables drawn as figures: localization recall per threshold, relative-pose evaluation."""
from __future__ import annotations

import textwrap
from typing import Mapping, Sequence

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure

from .figures import new_figure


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
    from ..evaluate import format_threshold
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
