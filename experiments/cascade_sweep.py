"""Choose the cascade's threshold: a pruner with ``cascade_inliers: T`` for every T of ``--thresholds``, from one
network pass a pair.

``python -m experiments.cascade_sweep --model lecot oanet cne --data hard20.h5 kitti2.h5 --thresholds 15 30 50 100
--estimator prosac --draws 10`` scores, on the pairs of every ``--data`` dump together, each preset as it is and
cascaded at each T: the pairs where ``--estimator`` finds at least T inliers among NN-ratio's matches take
NN-ratio's row (as the matcher keeps NN-ratio's matches there), the others the network's. Each row gives mAP5° (the
mean over ``--draws`` draws a pair), the share of pairs that reach the network, and the paired difference against
NN-ratio and against the uncascaded preset with its 95 % bootstrap interval over pairs
(:mod:`matchers.training.intervals`). The rows are those of ``evaluate --set cascade_inliers=T``.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from matchers.presets import PRESETS, PRUNER_PRESETS
from matchers.training.data import check_candidates, check_side_data, read_pairs
from matchers.training.evaluate import (ESTIMATOR_LABELS, evaluate_baseline, evaluate_model, nn_ratio_inliers,
                                        pruner)
from matchers.training.intervals import paired_interval, pose_scores


def sweep(model: str, pairs: list[dict], thresholds, estimator: str, draws: int, sets: dict) -> list[dict]:
    """Rows of preset ``model`` uncascaded and cascaded at each threshold, with NN-ratio's row first."""
    network = PRESETS[model]["name"]
    order = {"prosac_order": "decision"} if network == "lecot" and estimator != "prosac" else {}
    matcher = pruner(model, sets={**order, **sets})
    own = evaluate_model(matcher, network, pairs, estimator=estimator, draws=draws)
    nn = evaluate_baseline(pairs, ratio=0.8, mutual=True, estimator=estimator, draws=draws)
    counts = np.array([nn_ratio_inliers(p, estimator) for p in pairs])
    scores = {"NN-ratio(0.8, mutual)": pose_scores(nn), model: pose_scores(own)}
    rows = [{"method": name, "scores": s, "network": 0.0 if name.startswith("NN") else 1.0}
            for name, s in scores.items()]
    for t in thresholds:
        settled = counts >= t
        s = np.where(settled, scores["NN-ratio(0.8, mutual)"], scores[model])
        rows.append({"method": f"{model}, cascade_inliers={t}", "scores": s, "network": float(1 - settled.mean())})
    for row in rows:
        row["vs_nn"] = paired_interval(row["scores"], scores["NN-ratio(0.8, mutual)"])
        row["vs_own"] = paired_interval(row["scores"], scores[model])
    return rows


def table(rows: list[dict], est: str, num_pairs: int, draws: int) -> str:
    """Markdown of :func:`sweep` rows."""
    def cell(d):
        return f"{100 * d['mean']:+.2f} [{100 * d['lo']:+.2f}, {100 * d['hi']:+.2f}]"
    lines = [f"| method | mAP5° {est} | pairs through the network | − NN-ratio, 95 % interval | − uncascaded |",
             "|---|---|---|---|---|"]
    lines += [f"| {r['method']} | {100 * r['scores'].mean():.2f} | {100 * r['network']:.0f} % | {cell(r['vs_nn'])} | "
              f"{cell(r['vs_own'])} |" for r in rows]
    lines.append(f"\n{num_pairs} pairs, {draws} {est} draw{'s' if draws > 1 else ''} each; intervals: paired "
                 "bootstrap over pairs; values in points.")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", nargs="+", default=["lecot", "oanet", "cne"], choices=PRUNER_PRESETS)
    p.add_argument("--data", type=Path, nargs="+", required=True, help="dumps, scored together")
    p.add_argument("--thresholds", type=int, nargs="+", default=[15, 30, 50, 100])
    p.add_argument("--estimator", choices=("ransac", "prosac"), default="prosac")
    p.add_argument("--draws", type=int, default=10)
    p.add_argument("--max-candidates", type=int, default=None, help="the cap, as the matcher's max_candidates")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--save", type=Path, default=None,
                   help="also write every row's per-pair scores (.npz, one array a row) for paired comparisons")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    pairs = []
    for path in a.data:
        check_candidates(path, "ratio-mutual")
        pairs += read_pairs(path)
    sets = {"max_candidates": a.max_candidates} if a.max_candidates else {}
    saved = {}
    for model in a.model:
        for path in a.data:
            check_side_data(path, pruner(model).side)
        rows = sweep(model, pairs, a.thresholds, a.estimator, a.draws, sets)
        cap = f", max_candidates={a.max_candidates}" if a.max_candidates else ""
        print(f"\n### {model}{cap} on {', '.join(d.name for d in a.data)}\n", flush=True)
        print(table(rows, ESTIMATOR_LABELS[a.estimator], len(pairs), a.draws), flush=True)
        saved.update({row["method"] + cap: row["scores"] for row in rows})
        if a.save:
            np.savez(a.save, **saved)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
