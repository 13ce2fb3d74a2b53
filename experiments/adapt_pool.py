"""Map adaptation's held-out relative pose, pooled over maps, with paired intervals.

``python -m experiments.adapt_pool RUN [RUN ...] --draws 10 --threads 1`` finds every ``adapt.json`` under the run
folders (``localize --adapt`` writes one a split, ``loc_pipeline.adapt`` one a map) and scores each map's held-out
pairs (``map-val.h5``) with the original weights, the weights the run kept (the adapted file, or the original where
adaptation lost), the control's file where one was kept, NN-ratio (0.8, mutual) and, with ``--adalam``, AdaLAM, all
with ``--estimator`` and ``--draws`` draws a pair. It prints a row a map and, over the pairs of every map together, each method's mAP5° minus
NN-ratio's and minus the original's with the 95 % bootstrap interval over pairs (:mod:`matchers.training.intervals`),
and on the maps with a control, the adapted weights minus the control's.
The kept checkpoint was chosen on these pairs (with fewer draws), so its rows lean high.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from matchers.training.data import read_pairs
from matchers.training.evaluate import ESTIMATOR_LABELS, evaluate_baseline, evaluate_model, pruner
from matchers.training.intervals import interval_table, pose_scores

from experiments.adalam_eval import evaluate_adalam, parse_conf

NN_RATIO = "NN-ratio(0.8, mutual)"
ADALAM = "AdaLAM"


def adapt_reports(runs: list[Path]) -> list[Path]:
    """Every ``adapt.json`` under the run folders, in a stable order."""
    found = sorted({p for run in runs for p in Path(run).rglob("adapt.json")})
    if not found:
        raise SystemExit(f"no adapt.json under {', '.join(map(str, runs))} (runs of localize --adapt write them)")
    return found


def map_weights(report_path: Path, report: dict) -> dict[str, Path]:
    """The weights files a map's rows are scored with: ``original``, ``adapted`` (what the run kept), ``control``."""
    original = Path(report["original_weights"])
    kept = Path(report["matcher"].get("weights") or original) if report["kept"] == "adapted" else original
    out = {"original": original, "adapted": kept}
    control = report_path.parent / f"{report['matcher']['name']}_control.pth"
    if "control" in report:
        out["control"] = control if report["control"]["kept"] == "adapted" else original
    return out


def spread(pairs: list, most: int | None) -> list:
    """At most ``most`` of ``pairs``, spread evenly over the list (every k-th), or all of them."""
    return pairs[:: -(-len(pairs) // most)] if most and len(pairs) > most else pairs


def score_map(report_path: Path, estimator: str, draws: int, adalam: bool = False,
              max_pairs: int | None = None) -> dict[str, np.ndarray]:
    """Per held-out pair of one map (``max_pairs`` of them, spread evenly), each method's score (its share of draws
    within 5°); AdaLAM's (its default conf, on the stored 1-NN matches: ``experiments.adalam_eval``) too with
    ``adalam``."""
    report = json.loads(report_path.read_text())
    map_dir = Path(report.get("map_dir", report_path.parent))
    pairs = spread(read_pairs(map_dir / "map-val.h5"), max_pairs)
    network = report["matcher"]["name"]
    scores = {name: pose_scores(evaluate_model(pruner(report["preset"], weights=w), network, pairs,
                                               estimator=estimator, draws=draws))
              for name, w in map_weights(report_path, report).items()}
    scores[NN_RATIO] = pose_scores(evaluate_baseline(pairs, ratio=0.8, mutual=True, estimator=estimator, draws=draws))
    if adalam:
        scores[ADALAM] = pose_scores(evaluate_adalam(pairs, parse_conf([]), estimator, draws))
    return scores


def per_map_table(rows: list[tuple[str, dict[str, np.ndarray]]], methods: list[str]) -> str:
    """Markdown: a row a map, its pairs and each method's mAP5°."""
    lines = ["| map | held-out pairs | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
    for name, s in rows:
        cells = [f"{100 * s[m].mean():.1f}" if m in s else "—" for m in methods]
        lines.append(f"| {name} | {len(s[NN_RATIO])} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", type=Path, nargs="+", help="run folders of localize --adapt (or adapt workdirs)")
    p.add_argument("--estimator", choices=("ransac", "prosac"), default="prosac")
    p.add_argument("--draws", type=int, default=10)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--adalam", action="store_true", help="also score AdaLAM (its default conf) on the same pairs")
    p.add_argument("--max-pairs", type=int, default=None, help="at most this many held-out pairs a map, spread evenly")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    rows = []
    for path in adapt_reports(a.runs):
        rows.append((str(path.parent), score_map(path, a.estimator, a.draws, a.adalam, a.max_pairs)))
        print(f"scored {path}", flush=True)
    methods = ["original", "adapted", "control", NN_RATIO] + ([ADALAM] if a.adalam else [])
    print("\n" + per_map_table(rows, methods) + "\n")
    pooled = {m: np.concatenate([s[m] for _, s in rows]) for m in methods if all(m in s for _, s in rows)}
    est = ESTIMATOR_LABELS[a.estimator]
    for reference in (NN_RATIO, "original"):
        print(interval_table(list(pooled.items()), reference, f"mAP5° {est}") + "\n")
    controlled = [s for _, s in rows if "control" in s]
    if controlled:  # adapted against the equal-compute control, on the maps that have one
        both = {m: np.concatenate([s[m] for s in controlled]) for m in ("adapted", "control")}
        print(f"maps with a control ({len(controlled)}):\n" + interval_table(list(both.items()), "control",
                                                                            f"mAP5° {est}") + "\n")
    print(f"{len(rows)} maps, {a.draws} draw{'s' if a.draws > 1 else ''} a pair.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
