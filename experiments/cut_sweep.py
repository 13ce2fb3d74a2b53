"""Sweep a pruner's cut on its logit over a dump, one network pass a pair: the calibration of the inlier decision.

``python -m experiments.cut_sweep --model lecot:logit --data hard20.h5 --cuts 0 0.5 1 2 --draws 10`` prints one row
per cut with the relative-pose evaluator's numbers (``matchers.training.evaluate``): precision, recall, the matches
kept per pair, mAP5°/mAP20° with RANSAC (or ``--estimator prosac``) as the mean ± sd over ``--draws`` draws a pair,
and draw 0 alone. Each row is what ``evaluate --model lecot:logit@CUT`` gives,
without running the network once per cut: the network's outputs are decided again under each cut (LeCoT's
``logit_threshold``, OANet's and CNe's ``inlier_threshold``). ``--model NN-ratio`` sweeps the baseline's own knob the
same way, the ratio threshold (``--cuts 0.75 0.8 0.85``, with the mutual check unless ``--no-mutual``), as the
evaluator's NN-ratio rows score it. The cut at 0 was not chosen for the estimator that follows: on the wide
candidates, where one candidate in five is consistent, a stricter cut gives RANSAC a cleaner set, while PROSAC,
which samples the most confident matches first, loses from it (``docs/results.md``).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from matchers.candidates import stored_candidate_mask
from matchers.estimators import DRAW_METHODS
from matchers.protocol import GT_INLIER_THRESHOLD

from matchers.training import metrics
from matchers.training.data import candidate_mask, pair_quantities
from matchers.presets import PRESETS
from matchers.training.evaluate import (CUT_KEYS, ESTIMATOR_LABELS, PRUNER_PRESETS, _load_pairs, _row,
                                        evaluate_baseline, parse_model_spec, parse_sets, prediction, preset_kind,
                                        prune_pair, pruner, sets_label, unpruned)

SWEEP_CANDIDATES = ("nn", "wide", "ratio-mutual")
NN_RATIO = "NN-ratio"


def sweep(matcher, name: str, pairs: list[dict], cuts, candidates: str = "wide", draws: int = 10,
          estimator: str = "ransac") -> dict:
    """{cut: evaluator summary (``metrics.summarize``) plus ``kept`` (matches per pair)} of ``matcher`` (a
    :func:`matchers.training.evaluate.pruner`) deciding under each cut of ``cuts``, one network pass a pair."""
    key = CUT_KEYS[name]
    own = matcher.conf[key]
    rows = {cut: [] for cut in cuts}
    kept = {cut: [] for cut in cuts}
    try:
        for p in pairs:
            xs_all, ys_all = p["xs"].reshape(-1, 4), p["ys"].reshape(-1)
            idx = np.nonzero(candidate_mask(p, candidates))[0]
            xs, ys = xs_all[idx], ys_all[idx]
            dR, dt = p["Rs"].reshape(3, 3), p["ts"].reshape(3)
            pruned = None
            if len(xs) >= matcher.net.min_points:
                pruned = prune_pair(matcher, xs, pair_quantities(p, idx))
            for cut in cuts:
                if pruned is None:
                    pr = unpruned(p, idx)
                else:
                    matcher.conf[key] = cut
                    mask, confidence = matcher.decide(pruned.outputs)
                    pr = prediction(pruned, mask, matcher.order(pruned.outputs, confidence))
                rows[cut].append(_row(pr, xs, ys, ys_all, dR, dt, ransac=True, relative=candidates != "nn",
                                      estimator=estimator, draws=draws))
                kept[cut].append(float(pr["mask"].sum()))
    finally:
        matcher.conf[key] = own
    return {cut: {**metrics.summarize(rows[cut]), "kept": float(np.mean(kept[cut]))} for cut in cuts}


def sweep_ratio(pairs: list[dict], ratios, mutual: bool = True, draws: int = 10, estimator: str = "ransac") -> dict:
    """{ratio threshold: evaluator summary plus ``kept``} of NN-ratio (with the mutual check if ``mutual``) + RANSAC,
    the rows of :func:`matchers.training.evaluate.evaluate_baseline`."""
    out = {}
    for ratio in ratios:
        rows = evaluate_baseline(pairs, ratio=ratio, mutual=mutual, estimator=estimator, draws=draws)
        kept = [float(stored_candidate_mask(p["ratios"], p["mutuals"], p.get("ratios1"), ratio, mutual).sum())
                for p in pairs]
        out[ratio] = {**metrics.summarize(rows), "kept": float(np.mean(kept))}
    return out


def sweep_table(results: dict, spec: str, num_pairs: int, draws: int, knob: str = "cut",
                estimator: str = "ransac") -> str:
    """Markdown table of :func:`sweep` or :func:`sweep_ratio`: one row per value of the ``knob``."""
    est = ESTIMATOR_LABELS[estimator]
    lines = [f"| {spec}, {knob} | precision | recall | matches kept per pair | mAP5° {est}, mean ± sd | range | "
             f"mAP20° {est}, mean | mAP5° {est}, draw 0 |", "|---" * 8 + "|"]
    for cut, s in results.items():
        m5 = 100 * np.asarray(s.get("mAP5_ransac_draws", [s["mAP5_ransac"]]))
        m20 = 100 * np.asarray(s.get("mAP20_ransac_draws", [s["mAP20_ransac"]]))
        sd = f" ± {m5.std(ddof=1):.2f}" if len(m5) > 1 else ""
        lines.append(f"| {cut:g} | {100 * s['precision']:.2f} | {100 * s['recall']:.2f} | {s['kept']:.1f} | "
                     f"{m5.mean():.2f}{sd} | {m5.min():.2f}–{m5.max():.2f} | {m20.mean():.2f} | "
                     f"{100 * s['mAP5_ransac']:.2f} |")
    lines.append(f"\n{num_pairs} pairs, {draws} {est} draw{'s' if draws > 1 else ''} each (draw 0: evaluate's "
                 f"{est}; draws 1–{draws - 1}: matchers.estimators); precision against ys < {GT_INLIER_THRESHOLD:g}; "
                 "values in %.")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True,
                   help="a pruner preset with LeCoT's :DECISION (lecot:logit, lecot-ratio, oanet, cne-paper, ...), "
                        "or NN-ratio (its ratio threshold swept)")
    p.add_argument("--no-mutual", action="store_true", help="NN-ratio without the mutual check")
    p.add_argument("--weights", default=None, help="a weights file (default: the preset's bundled one)")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--candidates", choices=SWEEP_CANDIDATES, default=None, help="default: the preset's")
    p.add_argument("--cuts", type=float, nargs="+", required=True, help="the cuts on the network's logit")
    p.add_argument("--draws", type=int, default=10, help="draws a pair of the estimator (evaluate --draws)")
    p.add_argument("--estimator", choices=DRAW_METHODS, default="ransac",
                   help="the pose estimator: RANSAC, or PROSAC in the matcher's order (Pruned.order)")
    p.add_argument("--max-pairs", type=int, default=None)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a conf value of the matcher, e.g. prosac_order=mean (evaluate --set)")
    a = p.parse_args(argv)
    if a.draws < 1:
        p.error(f"--draws {a.draws}: a whole number >= 1")
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.model == NN_RATIO:
        if a.set:
            p.error("--set: a matcher conf value, not for --model NN-ratio")
        pairs = _load_pairs(a.data, a.max_pairs, "nn" if a.no_mutual else "ratio-mutual")
        spec = NN_RATIO + ("" if a.no_mutual else ", mutual")
        print(sweep_table(sweep_ratio(pairs, a.cuts, not a.no_mutual, a.draws, a.estimator), spec, len(pairs),
                          a.draws, "ratio threshold", a.estimator))
        return 0
    if a.no_mutual:
        p.error("--no-mutual: only with --model NN-ratio")
    try:
        name, decision, cut = parse_model_spec(a.model)
        sets = parse_sets(a.set, [a.model], a.estimator)
    except ValueError as e:
        p.error(str(e))
    if cut is not None:
        p.error(f"--model {a.model}: give the cuts with --cuts, not '@'")
    if name not in PRUNER_PRESETS:
        p.error(f"--model {a.model}: one of {', '.join(PRUNER_PRESETS)} or {NN_RATIO}")
    network = PRESETS[name]["name"]
    order = {"prosac_order": "decision"} if network == "lecot" and a.estimator != "prosac" else {}
    matcher = pruner(name, a.weights, a.candidates, decision, sets={**order, **sets})
    if network == "lecot" and matcher.conf["decision"] == "residual":
        p.error(f"--model {a.model}: the paper's residual rule has no logit cut; sweep {name}:logit or "
                f"{name}:residual_or_logit")
    candidates = a.candidates or preset_kind(name)
    pairs = _load_pairs(a.data, a.max_pairs, candidates)
    t0 = time.time()
    results = sweep(matcher, network, pairs, a.cuts, candidates, a.draws, a.estimator)
    spec = a.model + sets_label(sets)
    print(f"{spec} ({a.weights or 'bundled'}): {time.time() - t0:.1f} s", file=sys.stderr)
    print(sweep_table(results, spec, len(pairs), a.draws, estimator=a.estimator))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
