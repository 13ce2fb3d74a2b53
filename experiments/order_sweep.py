"""Compare the orders PROSAC samples a pruner's kept matches in, one network pass a pair: fitted orders of other cues.

``python -m experiments.order_sweep --model lecot --fit kitti1.h5 temple.h5 --data hard20.h5 kitti2_val.h5
--orders decision recorded log_residual+logit+ratio+mutual+dscale+dori --draws 10`` runs the matcher once a pair
over the wide candidates of every dump, keeps its default decision, and scores each order of that same kept set by
ten PROSAC draws a pair, the relative-pose evaluator's rows (``matchers.training.evaluate``). An order is

- ``decision``: the matcher's ``prosac_order: decision`` (the decision's confidence);
- ``recorded``: LeCoT's ``prosac_order: fitted`` with the weights file's ``meta.order_weights``;
- ``CUE+CUE+…``: a linear score of the cues :data:`CUES`, fitted as ``matchers.training.fit_order`` does (a
  logistic regression of GT consistency on the kept candidates of the ``--fit`` dumps, every pair weighing the
  same); ``…@all`` fits on every candidate instead of the kept ones.

The cues beyond the four of LeCoT's ``fitted`` order are experiments, not matcher options: none of them scored
above the recorded order by more than one pair of hard20. The ``--fit`` dumps must be training dumps, not the ones
scored.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from matchers.lecot import fitted_order_weights, order_features
from matchers.protocol import GT_INLIER_THRESHOLD

from matchers.training import metrics
from matchers.training.data import candidate_mask, check_candidates, pair_quantities, read_pairs
from matchers.training.evaluate import ESTIMATOR_LABELS, MODELS, _row, prediction, prune_pair, pruner, unpruned
from matchers.training.fit_order import fit_logistic

SHARED_CUES = ("ratio", "mutual", "dscale", "dori")
LECOT_CUES = ("log_residual", "logit", "w0", "w0b", "w1b", "w2", "in1", "in2")
CUES = {"lecot": LECOT_CUES + SHARED_CUES, "oanet": ("logit",) + SHARED_CUES, "cne": ("logit",) + SHARED_CUES}
"""The cues a fitted order may combine, each (N,) over a pair's candidates. ``log_residual``, ``logit``, ``ratio``
and ``mutual`` are LeCoT's :data:`matchers.lecot.ORDER_FEATURES` (OANet's and CNe's ``logit``: the last logit minus
the cut); ``w0`` is LeCoT's first block's other logit, ``w0b``/``w1b`` the second block's on the survivors of the
first halving, ``w2`` its last on the survivors of the second (−5 for a candidate that did not survive), ``in1`` and
``in2`` the two survival flags; ``dscale`` is |log scale ratio − its median over the kept set| and ``dori`` the
orientation difference's angular distance (radians) to its circular mean over the kept set, AdaLAM's consistency."""
DROPPED = -5.0


def pair_cues(name: str, matcher, out: dict, quantities: dict, kept: np.ndarray) -> dict[str, np.ndarray]:
    """Every cue of :data:`CUES` [``name``] on one pruned pair (outputs ``out``, side ``quantities`` (N,), the
    decision's ``kept`` mask); the geometric ones only where the dump has the scales and orientations (0 where
    nothing is kept, whose order does not matter)."""
    q = {k: v[None] for k, v in quantities.items()}
    if name == "lecot":
        base = order_features(out, q, matcher.conf["inlier_threshold"], float(matcher.conf["logit_threshold"]))
        cues = {k: v[0].numpy().astype(np.float64) for k, v in base.items()}
        n = len(kept)
        logits = [x[0].float().numpy() for x in out["logits"]]
        cues["w0"] = logits[0].astype(np.float64)
        survivors = [out["indices"][0][0].numpy(), out["indices"][1][0].numpy()]
        for key, value, at in (("w0b", logits[2], survivors[0]), ("w1b", logits[3], survivors[0]),
                               ("w2", logits[4], survivors[1])):
            column = np.full(n, DROPPED)
            column[at] = value
            cues[key] = column
        for key, at in (("in1", survivors[0]), ("in2", survivors[1])):
            cues[key] = np.isin(np.arange(n), at).astype(np.float64)
    else:
        cut = matcher.threshold() if hasattr(matcher, "threshold") else float(matcher.conf["inlier_threshold"])
        cues = {"logit": out["logits"][-1][0].float().numpy().astype(np.float64) - cut,
                "ratio": quantities["ratio"].numpy().astype(np.float64),
                "mutual": quantities["mutual"].numpy().astype(np.float64)}
    if "log_scale" in quantities:
        log_scale = quantities["log_scale"].numpy().astype(np.float64)
        cues["dscale"] = np.abs(log_scale - np.median(log_scale[kept])) if kept.any() else np.zeros(len(kept))
    if "ori_diff" in quantities:
        angle = quantities["ori_diff"].numpy().astype(np.float64) * (math.pi / 180.0)
        mean = math.atan2(np.sin(angle[kept]).sum(), np.cos(angle[kept]).sum()) if kept.any() else 0.0
        cues["dori"] = np.abs(np.angle(np.exp(1j * (angle - mean)))) if kept.any() else np.zeros(len(kept))
    return cues


def run_dump(name: str, matcher, path: str | Path, progress: bool = True, max_pairs: int | None = None) -> list[dict]:
    """One record a pair of dump ``path``'s wide candidates: points, labels, pose, and (enough candidates for the
    network) the kept mask, the matcher's own order and :func:`pair_cues`."""
    check_candidates(path, "wide")
    records = []
    for p in tqdm(read_pairs(path)[:max_pairs], desc=f"order_sweep {Path(path).name}", disable=not progress):
        idx = np.nonzero(candidate_mask(p, "wide"))[0]
        rec = {"pair": p, "idx": idx}
        if len(idx) >= matcher.net.min_points:
            quantities = pair_quantities(p, idx)
            pruned = prune_pair(matcher, p["xs"].reshape(-1, 4)[idx], quantities)
            kept = pruned.inliers[0].numpy()
            rec.update(pruned=pruned, kept=kept, cues=pair_cues(name, matcher, pruned.outputs, quantities, kept))
        records.append(rec)
    return records


def parse_order(spec: str, name: str) -> tuple[tuple[str, ...], bool]:
    """(cues, fit on every candidate) of a ``CUE+CUE[@all]`` order; a ValueError names an unknown cue."""
    cues, _, population = spec.partition("@")
    if population not in ("", "all"):
        raise ValueError(f"order {spec!r}: the only population is '@all', not '@{population}'")
    names = tuple(c for c in cues.split("+") if c)
    unknown = [c for c in names if c not in CUES[name]]
    if not names or unknown:
        raise ValueError(f"order {spec!r}: {', '.join(unknown) or 'no cue'}; {name}'s cues are "
                         f"{', '.join(CUES[name])}")
    return names, population == "all"


def fit(records: list[dict], cues: tuple[str, ...], every: bool, l2: float = 1e-4) -> np.ndarray:
    """The coefficients of a logistic regression of GT consistency on ``cues`` of the kept (``every``: all)
    candidates of ``records``, every pair weighing the same."""
    x, y, w = [], [], []
    for rec in records:
        if "cues" not in rec:
            continue
        use = np.ones(len(rec["kept"]), bool) if every else rec["kept"]
        if not use.any():
            continue
        missing = [c for c in cues if c not in rec["cues"]]
        if missing:
            raise ValueError(f"cue {', '.join(missing)} needs the dump's scales and orientations (format 3)")
        x.append(np.stack([rec["cues"][c][use] for c in cues], 1))
        y.append(rec["pair"]["ys"].reshape(-1)[rec["idx"]][use] < GT_INLIER_THRESHOLD)
        w.append(np.full(int(use.sum()), 1.0 / use.sum()))
    if not x:
        raise ValueError("no pair of the --fit dumps has candidates to fit on")
    coef, _ = fit_logistic(np.concatenate(x), np.concatenate(y), np.concatenate(w), l2)
    return coef


def score(records: list[dict], order_of, draws: int = 10, estimator: str = "prosac") -> dict:
    """The evaluator's summary (``metrics.summarize``) of the kept sets of ``records`` sampled in the order
    ``order_of(record)`` (N,), larger first; pairs too small for the network keep every candidate in ratio order."""
    rows = []
    for rec in records:
        p, idx = rec["pair"], rec["idx"]
        xs_all, ys_all = p["xs"].reshape(-1, 4), p["ys"].reshape(-1)
        if "cues" in rec:
            pr = prediction(rec["pruned"], order=torch.from_numpy(np.asarray(order_of(rec), np.float32))[None])
        else:
            pr = unpruned(p, idx)
        rows.append(_row(pr, xs_all[idx], ys_all[idx], ys_all, p["Rs"].reshape(3, 3), p["ts"].reshape(3),
                         ransac=True, relative=True, estimator=estimator, draws=draws))
    return metrics.summarize(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", choices=MODELS, required=True,
                   help="the network, on the wide candidates of its recommended preset")
    p.add_argument("--weights", default=None, help="a weights file (default: the bundled wide one)")
    p.add_argument("--fit", type=Path, nargs="*", default=[], help="training dumps the fitted orders are fitted on")
    p.add_argument("--data", type=Path, nargs="+", required=True, help="dumps the orders are scored on")
    p.add_argument("--orders", nargs="+", default=["decision"], help="decision, recorded, or CUE+CUE+…[@all]")
    p.add_argument("--draws", type=int, default=10)
    p.add_argument("--estimator", choices=("prosac", "ransac"), default="prosac")
    p.add_argument("--max-pairs", type=int, default=None, help="the first pairs of each dump only")
    p.add_argument("--l2", type=float, default=1e-4)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    try:
        fitted = {o: parse_order(o, a.model) for o in a.orders if o not in ("decision", "recorded")}
    except ValueError as e:
        p.error(str(e))
    if fitted and not a.fit:
        p.error(f"--orders {' '.join(fitted)}: fitted orders need --fit training dumps")
    if "recorded" in a.orders and a.model != "lecot":
        p.error("--orders recorded: only LeCoT's weights files record a fitted order")
    matcher = pruner(a.model, a.weights, "wide", sets={"prosac_order": "decision"} if a.model == "lecot" else None)
    progress = not a.no_progress
    training = [rec for path in a.fit for rec in run_dump(a.model, matcher, path, progress, a.max_pairs)]
    scored = {path.name: run_dump(a.model, matcher, path, progress, a.max_pairs) for path in a.data}
    weights = {"decision": None}
    if "recorded" in a.orders:
        weights["recorded"] = fitted_order_weights(getattr(matcher, "weights_path", None))
    for order, (cues, every) in fitted.items():
        weights[order] = dict(zip(cues, fit(training, cues, every, a.l2).tolist()))
    est = ESTIMATOR_LABELS[a.estimator]
    lines = [f"| {a.model} order | " + " | ".join(f"{n} mAP5° {est}, mean ± sd" for n in scored) + " |",
             "|---" * (len(scored) + 1) + "|"]
    for order in a.orders:
        w = weights[order]
        if w is None:
            def order_of(rec):
                return rec["pruned"].order[0].numpy()
        else:
            def order_of(rec, w=w):
                return sum(c * rec["cues"][k] for k, c in w.items())
        cells = []
        for records in scored.values():
            s = score(records, order_of, a.draws, a.estimator)
            m5 = 100 * np.asarray(s.get("mAP5_ransac_draws", [s["mAP5_ransac"]]))
            cells.append(f"{m5.mean():.2f} ± {m5.std(ddof=1):.2f}" if len(m5) > 1 else f"{m5[0]:.2f}")
        lines.append(f"| {order} | " + " | ".join(cells) + " |")
        if w is not None:
            print(json.dumps({"order": order, "weights": w}), flush=True)
    print("\n".join(lines))
    print(f"\n{a.draws} {est} draws a pair; the kept set of the default decision; fitted on "
          f"{', '.join(f.name for f in a.fit) or 'nothing'}.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
