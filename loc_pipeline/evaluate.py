"""Stage 6: pose accuracy — share of queries within each (metres, degrees) threshold, per condition.

Errors as hloc's Cambridge evaluator: e_t = ‖c_gt − c_est‖ between camera centres, e_R = the angle of
R_gtᵀ R_est. A query without a pose (failed, or absent from the results) counts as outside every threshold
(e_t = inf, e_R = 180°). Results are matched to ground truth by name, or by basename where that is unique, as hloc's files have basenames.
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Sequence

import numpy as np
import pycolmap

from .formats.io import atomic_write_text, read_poses


def pose_errors(gt: pycolmap.Rigid3d, est: pycolmap.Rigid3d | None) -> tuple[float, float]:
    """(translation error in model units, rotation error in degrees) of world-to-camera poses."""
    if est is None:
        return float("inf"), 180.0
    c_gt = gt.inverse().translation
    c_est = est.inverse().translation
    R = gt.rotation.matrix().T @ est.rotation.matrix()
    cos = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    return float(np.linalg.norm(c_gt - c_est)), float(np.degrees(np.arccos(cos)))


def recall(errors: np.ndarray, thresholds: Sequence[tuple[float, float]]) -> list[float]:
    """Percentage of rows (e_t, e_R) within each (t, R) threshold."""
    if len(errors) == 0:
        return [float("nan")] * len(thresholds)
    return [100.0 * float(np.mean((errors[:, 0] <= t) & (errors[:, 1] <= r))) for t, r in thresholds]


def evaluate(results: dict[str, pycolmap.Rigid3d], gt: dict[str, pycolmap.Rigid3d], conditions: dict[str, str],
             thresholds: Sequence[tuple[float, float]]) -> dict:
    """Per-query errors and, per condition (and 'all'), recall at each threshold and median errors.

    A result is found by its full name, or by its basename (hloc writes basenames) where only one query of
    ``gt`` has that basename.
    """
    by_base = {name.split("/")[-1]: pose for name, pose in results.items()}
    gt_bases = Counter(name.split("/")[-1] for name in gt)
    per_query = {}
    for name, pose_gt in gt.items():
        base = name.split("/")[-1]
        est = results.get(name, by_base.get(base) if gt_bases[base] == 1 else None)
        per_query[name] = pose_errors(pose_gt, est)
    summary = summarize(per_query, conditions, thresholds)
    return {"per_query": per_query, "summary": summary, "thresholds": [list(t) for t in thresholds]}


def summarize(errors: dict[str, tuple[float, float]], conditions: dict[str, str],
              thresholds: Sequence[tuple[float, float]]) -> dict:
    """Recall per threshold, query counts and median errors per condition (plus 'all' if several)."""
    summary = {}
    groups = sorted(set(conditions.get(n, "all") for n in errors))
    for cond in groups + (["all"] if len(groups) > 1 else []):
        names = [n for n in errors if cond == "all" or conditions.get(n, "all") == cond]
        errs = np.array([errors[n] for n in names], dtype=np.float64).reshape(-1, 2)
        summary[cond] = {"recall": recall(errs, thresholds), "num_queries": len(names),
                         "median_t": float(np.median(errs[:, 0])) if len(errs) else float("nan"),
                         "median_R": float(np.median(errs[:, 1])) if len(errs) else float("nan"),
                         "num_localized": int(np.sum(np.isfinite(errs[:, 0])))}
    return summary


def resolve_thresholds(setting, dataset_thresholds) -> list[tuple[float, float]]:
    """Config ``evaluation.thresholds``: null (the dataset's), 'aachen', 'paper' (1 m, 10°) or a list."""
    from .datasets.base import AACHEN_THRESHOLDS, PAPER_THRESHOLDS
    if setting is None:
        return [tuple(t) for t in dataset_thresholds]
    if setting == "aachen":
        return list(AACHEN_THRESHOLDS)
    if setting == "paper":
        return list(PAPER_THRESHOLDS)
    return [tuple(t) for t in setting]


def format_threshold(t: Sequence[float]) -> str:
    return f"({t[0]:g}m, {t[1]:g}°)"


def format_table(summary: dict, thresholds: Sequence[tuple[float, float]], title: str = "") -> str:
    """Markdown table: conditions × thresholds, plus localized count and median errors."""
    head = "| condition | " + " | ".join(format_threshold(t) for t in thresholds) + " | localized | median e_t, e_R |"
    lines = ([f"**{title}**", ""] if title else []) + [head, "|" + "---|" * (len(thresholds) + 3)]
    for cond, s in summary.items():
        cells = " | ".join(f"{r:.1f}" for r in s["recall"])
        lines.append(f"| {cond} | {cells} | {s['num_localized']}/{s['num_queries']} | "
                     f"{s['median_t']:.3f} m, {s['median_R']:.2f}° |")
    return "\n".join(lines)


def write_per_query_csv(path: Path, evaluation: dict, conditions: dict[str, str]) -> Path:
    rows = ["name,condition,error_t_m,error_R_deg\n"] + [
        f"{n},{conditions.get(n, 'all')},{e[0]:.6f},{e[1]:.6f}\n" for n, e in evaluation["per_query"].items()]
    atomic_write_text(Path(path), "".join(rows))
    return Path(path)


def main(results: Path, gt: Path | dict, conditions: dict[str, str], thresholds, csv_path: Path | None = None) -> dict:
    """Evaluate a results file against ground truth (a poses file or dict)."""
    gt_poses = read_poses(gt) if not isinstance(gt, dict) else gt
    evaluation = evaluate(read_poses(results), gt_poses, conditions, thresholds)
    if csv_path is not None:
        write_per_query_csv(csv_path, evaluation, conditions)
    return evaluation
