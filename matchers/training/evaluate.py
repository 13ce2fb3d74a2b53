"""Evaluate pruners and baselines on an OANet-format dump by the OANet protocol (spec §6).

``python -m matchers.training.evaluate --model lecot oanet cne --data castle.h5`` prints one markdown row per
method: precision/recall/F-score against ``ys < 1e-4`` and mAP5°/mAP20° with and without RANSAC, plus the
baselines NN + RANSAC, NN-ratio(0.8) + RANSAC and NN-ratio(0.8, mutual) + RANSAC in the same run.

Each ``--model`` is a pruner preset (:data:`matchers.presets.PRESETS`): ``lecot`` is the ``lecot`` preset (the wide
candidates, its bundled weights and decision), ``lecot-ratio`` the network on NN-ratio's matches, ``lecot-paper`` the
paper's protocol (every 1-NN match, the residual rule). The network decides as that matcher does
(:meth:`matchers.pruner.PrunerMatcher.prune`); the evaluator fits the pose itself instead of the preset's post-step
(``--estimator``), and without RANSAC recovers it from ê on the correspondences the network scores highest. Only
PROSAC reads a PROSAC order, so under another estimator LeCoT ranks by its decision and any weights file can be
scored; with PROSAC the ``lecot`` preset's fitted order needs a file that records one (else ``--set
prosac_order=decision``).
``NAME:DECISION`` changes LeCoT's inlier decision (``lecot:logit``, ``lecot:residual``), ``@CUT`` the cut on the
network's logit (``lecot:logit@1``, ``oanet@2``: LeCoT's ``logit_threshold``, OANet's and CNe's
``inlier_threshold``). On the NN-ratio or wide candidates, recall is counted against every ground-truth inlier of the
1-NN set, and a pair with fewer candidates than the network accepts keeps them all (``small_input: nn``).
``--candidates KIND`` gives every model the candidates of KIND instead of its preset's (with the bundled weights for
KIND unless ``--weights``; the rows say so); ``union`` runs the networks on every 1-NN match and also keeps the
NN-ratio (0.8, mutual) matches whatever they decide. ``--estimator prosac|magsac`` fits the poses with OpenCV USAC
instead of RANSAC (:mod:`matchers.estimators`); ``--oracle`` adds the estimator on the GT-consistent 1-NN matches
and each method's share of the headroom above NN-ratio (0.8, mutual) that it closes; ``--candidate-recall`` prints
how many of the GT-consistent 1-NN matches each kind of candidates holds. ``--draws K`` scores each pair K times with
RANSAC or PROSAC (generator states of their own) and adds mAP as mean ± sd over the draws: one estimate per pair is
one draw, and a pair near the edge of success flips with any change of its input. ``--set prosac_order=mean``
(``SETTABLE``) gives the networks that have the key that conf value, named in their rows.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml

import matchers
from matchers.base import USER_ERROR_EXIT, UserError
from matchers.candidates import stored_candidate_mask
from matchers.estimators import DRAW_METHODS, ransac_filter
from matchers.protocol import GT_INLIER_THRESHOLD, RANSAC_THRESHOLD, RATIO_THRESHOLD
from matchers.presets import CANDIDATE_KINDS, PRESETS, PRUNER_PRESETS
from matchers.pruner import LOGIT_CUT_KEYS as CUT_KEYS, PrunerMatcher, Pruned, candidate_kind, recorded_kinds

from . import metrics
from .intervals import interval_table, pose_scores
from .data import CANDIDATES, candidate_mask, check_candidates, check_side_data, pair_quantities, read_pairs

MODELS = ("lecot", "oanet", "cne")
"""The networks, and the default ``--model`` presets (their recommended configurations)."""


def preset_kind(name: str) -> str:
    """The kind of candidates (``wide``, ``ratio-mutual``, ``nn``) pruner preset ``name`` gives its network."""
    return candidate_kind(matchers.resolved(name))


def pruner(name: str, weights: str | Path | None = None, candidates: str | None = None,
           decision: str | None = None, cut: float | None = None, sets: dict | None = None) -> PrunerMatcher:
    """The matcher of pruner preset ``name`` without its post-step: with ``weights`` if given (else the preset's
    bundled file), the ``candidates`` of another kind if given (``union``: every 1-NN match), LeCoT's ``decision`` and
    the logit ``cut`` (``CUT_KEYS``) if given; ``sets`` are conf values (``--set``) for the keys it has."""
    if name not in PRUNER_PRESETS:
        raise ValueError(f"unknown model '{name}'; choose from {', '.join(PRUNER_PRESETS)}")
    section = {k: v for k, v in PRESETS[name].items() if k != "name"}
    network = PRESETS[name]["name"]
    if network != "lecot" and decision is not None:
        raise ValueError(f"{name}:{decision}: only lecot has other inlier decisions")
    conf = {**section, "ransac": None}
    if weights:
        conf["weights"] = str(weights)
    if candidates is not None:
        conf.update(CANDIDATE_KINDS["nn" if candidates == "union" else candidates])
    if decision is not None:
        conf["decision"] = decision
    if cut is not None:
        conf[CUT_KEYS[network]] = cut
    conf.update(own_sets(network, sets))
    return matchers.get(network)(conf).eval()


SETTABLE = {"prosac_order": ("prosac",), "amp": (), "cascade_inliers": (), "max_candidates": ()}
"""The conf keys ``--set`` may give, with the estimators they need (none: any). Every other key is set by another
option (``--weights``, ``--candidates``, ``--estimator``, ``NAME:DECISION@CUT``) or has no effect on these rows (the
post-step is off, a set too small for the network is kept as it is)."""


def parse_sets(assignments: list[str], models: list[str], estimator: str = "ransac") -> dict:
    """The ``--set KEY=VALUE`` conf values (YAML scalars) for the matchers of ``models``; a ValueError names an
    assignment without '=', a key not in ``SETTABLE`` or none of ``models`` has, or one ``estimator`` ignores."""
    sets = {}
    networks = sorted({PRESETS[m]["name"] for m in (parse_model_spec(spec)[0] for spec in models) if m in PRESETS})
    for text in assignments:
        key, eq, value = text.partition("=")
        if not eq or not key:
            raise ValueError(f"--set {text}: write KEY=VALUE, e.g. prosac_order=mean")
        bare = key.removeprefix("matcher.")
        if key not in SETTABLE:
            hint = f"; write {bare}=…" if bare != key and bare in SETTABLE else ""
            raise ValueError(f"--set {key}: the evaluator takes {', '.join(SETTABLE)}{hint} (the other conf keys are "
                             "set by --weights, --candidates, --estimator and NAME:DECISION@CUT, or do nothing here)")
        if not any(key in matchers.get(n).default_conf for n in networks if n in MODELS):
            raise ValueError(f"--set {key}: no conf key of {', '.join(networks) or 'the models'}")
        if SETTABLE[key] and estimator not in SETTABLE[key]:
            raise ValueError(f"--set {key}: only with --estimator {' or '.join(SETTABLE[key])}, "
                             f"the estimator it changes")
        sets[key] = yaml.safe_load(value)
    return sets


def own_sets(name: str, sets: dict | None) -> dict:
    """The entries of ``sets`` that matcher ``name``'s conf has."""
    return {k: v for k, v in (sets or {}).items() if k in matchers.get(name).default_conf}


def sets_label(sets: dict) -> str:
    """What a row's name adds for its ``--set`` values, e.g. `` [prosac_order=mean]``; nothing for none."""
    return " [" + ", ".join(f"{k}={v}" for k, v in sets.items()) + "]" if sets else ""


def parse_model_spec(spec: str) -> tuple[str, str | None, float | None]:
    """(pruner preset, LeCoT decision or None, logit cut or None) of a ``--model`` entry ``PRESET[:DECISION][@CUT]``."""
    head, at, cut = spec.partition("@")
    model, _, decision = head.partition(":")
    try:
        return model, decision or None, float(cut) if at else None
    except ValueError:
        raise ValueError(f"--model {spec}: the cut after '@' must be a number, got {cut!r}") from None


def network_conf(name: str, weights: str | Path | None) -> dict:
    """A conf of network ``name`` that loads ``weights`` (a file, or random for None) whatever it was trained for: the
    candidates the file records (else the wide ones), no post-step, LeCoT ranking by its decision. For using the
    network alone (training, benchmarks), never for matching."""
    kinds = recorded_kinds(Path(weights)) if weights else []
    conf = {"weights": str(weights) if weights else "random", **CANDIDATE_KINDS[kinds[0] if kinds else "wide"],
            "ransac": None}
    return {**conf, "prosac_order": "decision"} if name == "lecot" else conf


def build_model(name: str, side=()) -> torch.nn.Module:
    """A fresh network ``name`` (lecot, oanet, cne), as its matcher builds it, with input channels for the side cues
    ``side``."""
    if name not in MODELS:
        raise ValueError(f"unknown model '{name}'; choose from {', '.join(MODELS)}")
    return matchers.get(name)({**network_conf(name, None), "side": list(side)}).net


def load_model(name: str, weights: str | Path | None = None) -> torch.nn.Module:
    """The network of pruner preset ``name`` (a bare name is the network's recommended preset) with ``weights``, a
    file (a training checkpoint, an exported or official file), else the preset's bundled file."""
    if name not in PRUNER_PRESETS:
        raise ValueError(f"unknown model '{name}'; choose from {', '.join(PRUNER_PRESETS)}")
    if weights is None:
        return pruner(name).net
    network = PRESETS[name]["name"]
    return matchers.get(network)(network_conf(network, weights)).net


def prune_pair(model: PrunerMatcher, xs: np.ndarray, quantities: dict[str, torch.Tensor]) -> Pruned:
    """The matcher's :class:`~matchers.pruner.Pruned` on one pair (N, 4) with its side ``quantities`` (N,)."""
    return model.prune(torch.from_numpy(np.ascontiguousarray(xs, np.float32))[None, None],
                       {k: v[None] for k, v in quantities.items()})


def prediction(pruned: Pruned, mask: torch.Tensor | None = None, order: torch.Tensor | None = None) -> dict:
    """One pair's decision as the rows score it: inlier ``mask``, ê and the network's ``scores`` (larger = more
    likely an inlier) for the non-RANSAC decomposition, and the matcher's ``order`` (:attr:`Pruned.order`, which
    PROSAC samples in); ``mask`` and ``order`` (1, N) replace the pruned ones when given (another cut on the same
    outputs)."""
    mask = pruned.inliers if mask is None else mask
    order = pruned.order if order is None else order
    return {"mask": mask[0].cpu().numpy(), "E": pruned.outputs["essential"][0].double().cpu().numpy(),
            "scores": pruned.score[0].double().cpu().numpy(), "order": order[0].double().cpu().numpy()}


def unpruned(p: dict, idx: np.ndarray) -> dict:
    """The decision on a pair whose candidates ``idx`` are too few for the network: all kept, in ratio order."""
    return {"mask": np.ones(len(idx), bool), "E": None, "order": -p["ratios"].reshape(-1)[idx]}


def evaluate_model(model, name: str, pairs: list[dict], ransac: bool = True, max_corr: int | None = None,
                   rng: np.random.Generator | None = None, decision: str = "residual",
                   candidates: str | None = None, side=(), estimator: str = "ransac", draws: int = 1) -> list[dict]:
    """Per-pair rows (prec, rec, err_q/err_t with and without RANSAC; ``draws`` > 1: :func:`pose_draws`) of one
    matcher (:func:`pruner`), or of a bare network (one being trained, fed the side cues ``side``), which then
    decides as matcher ``name`` with ``decision``. ``candidates``: the kind the dump's pairs are restricted to, by
    default a matcher's own (a bare network needs it given). The pose with "RANSAC" is ``estimator``'s
    (:mod:`matchers.estimators`); ``prosac`` samples the kept matches in the matcher's order (:attr:`Pruned.order`;
    their ratio's where the set is too small for the network)."""
    if not isinstance(model, PrunerMatcher):
        if candidates is None:
            raise ValueError("evaluate_model: give the candidates a bare network is scored on")
        conf = {**network_conf(name, None), **({"decision": decision} if name == "lecot" else {})}
        model = matchers.get(name).around(model, {**conf, "side": list(side)})
    candidates = candidates or candidate_kind(model.conf)
    cap, cascade = model.conf.get("max_candidates"), model.conf.get("cascade_inliers")
    rows = []
    for p in pairs:
        settled = settled_by_nn_ratio(p, cascade, estimator) if cascade else None
        if settled is not None:
            rows.append({**baseline_row(p, settled, estimator, draws), "network": False})
            continue
        xs_all, ys_all = p["xs"].reshape(-1, 4), p["ys"].reshape(-1)
        idx = np.nonzero(candidate_mask(p, candidates))[0]
        if cap and len(idx) > cap:
            idx = np.sort(idx[np.argsort(p["ratios"].reshape(-1)[idx], kind="stable")[:cap]])
        if max_corr and len(idx) > max_corr:
            idx = idx[np.sort((rng or np.random.default_rng(0)).choice(len(idx), max_corr, replace=False))]
        xs, ys = xs_all[idx], ys_all[idx]
        dR, dt = p["Rs"].reshape(3, 3), p["ts"].reshape(3)
        if len(xs) >= model.net.min_points:
            pr = prediction(prune_pair(model, xs, pair_quantities(p, idx)))
        else:
            pr = unpruned(p, idx)
        if candidates == "union":
            pr["mask"] = pr["mask"] | candidate_mask(p, "ratio-mutual")[idx]
        rows.append({**_row(pr, xs, ys, ys_all, dR, dt, ransac, relative=candidates in ("ratio-mutual", "wide"),
                            estimator=estimator, draws=draws), "network": len(xs) >= model.net.min_points})
    return rows


def _row(pr: dict, xs, ys, ys_all, dR, dt, ransac: bool, relative: bool, estimator: str = "ransac",
         draws: int = 1) -> dict:
    """One pair's P/R (recall against every GT inlier of the 1-NN set when ``relative``) and pose errors."""
    if relative:
        tp = float(np.sum(pr["mask"] & (ys < GT_INLIER_THRESHOLD)))
        prec = tp / max(float(pr["mask"].sum()), 1.0)
        rec = tp / max(float(np.sum(ys_all < GT_INLIER_THRESHOLD)), 1.0)
    else:
        prec, rec = metrics.precision_recall(pr["mask"], ys)
    row = {"prec": prec, "rec": rec}
    if pr["E"] is None:
        row.update(err_q_noransac=metrics.FAIL[0], err_t_noransac=metrics.FAIL[1])
    else:
        eq, et = metrics.eval_nondecompose(xs[:, :2], xs[:, 2:], pr["E"], dR, dt, pr["scores"])
        row.update(err_q_noransac=eq, err_t_noransac=et)
    if ransac:
        eq, et = metrics.eval_decompose(xs[:, :2], xs[:, 2:], dR, dt, mask=pr["mask"], method=estimator,
                                        confidence=pr["order"])
        row.update(err_q_ransac=eq, err_t_ransac=et)
        if draws > 1:
            row["ransac_draws"] = pose_draws(xs, dR, dt, pr["mask"], draws, estimator, pr["order"])
    return row


def pose_draws(xs: np.ndarray, dR, dt, mask: np.ndarray, draws: int, estimator: str = "ransac",
               confidence: np.ndarray | None = None) -> list[tuple[float, float]]:
    """(err_q, err_t) of ``estimator``'s draws 1 … ``draws`` − 1 on the masked correspondences (``xs`` (N, 4);
    PROSAC in the order of ``confidence``): the same pair scored again with generator states of their own
    (:mod:`matchers.estimators`); draw 0 is the row's own."""
    return [metrics.eval_decompose(xs[:, :2], xs[:, 2:], dR, dt, mask=mask, method=estimator, confidence=confidence,
                                   draw=k) for k in range(1, draws)]


def evaluate_baseline(pairs: list[dict], ratio: float | None = None, mutual: bool = False,
                      estimator: str = "ransac", draws: int = 1) -> list[dict]:
    """NN (+ ratio test, + mutual check) + RANSAC rows; the mask is all correspondences, or those hloc's
    ``nearest_neighbor`` keeps with ``ratio_threshold: ratio`` and ``do_mutual_check: mutual``. ``estimator``
    fits the pose (``prosac`` samples by ascending ratio, best first)."""
    rows = []
    for p in pairs:
        ys = p["ys"].reshape(-1)
        if ratio is None and not mutual:
            mask = np.ones(len(ys), bool)
        else:
            mask = stored_candidate_mask(p["ratios"], p["mutuals"], p.get("ratios1"), ratio, mutual)
        rows.append(baseline_row(p, mask, estimator, draws))
    return rows


def baseline_row(p: dict, mask: np.ndarray, estimator: str = "ransac", draws: int = 1) -> dict:
    """A pair's row of a fixed mask of its 1-NN matches: P/R, and the estimator's pose (by ascending ratio)."""
    prec, rec = metrics.precision_recall(mask, p["ys"].reshape(-1))
    eq, et = _pose(p, mask, estimator)
    return {"prec": prec, "rec": rec, "err_q_ransac": eq, "err_t_ransac": et, **_draws(p, mask, draws, estimator)}


def nn_ratio_mask(p: dict) -> np.ndarray:
    """A dump pair's NN-ratio (0.8, mutual) matches among its 1-NN matches."""
    return stored_candidate_mask(p["ratios"], p["mutuals"], p.get("ratios1"), RATIO_THRESHOLD, True)


def nn_ratio_inliers(p: dict, estimator: str) -> int:
    """What the cascade counts on a dump pair (:mod:`matchers.cascade`): ``estimator``'s inliers among NN-ratio's
    matches (PROSAC by ascending ratio); 0 with fewer than 5 matches."""
    mask = nn_ratio_mask(p)
    if mask.sum() < 5:
        return 0
    xs = p["xs"].reshape(-1, 4)[mask].astype(np.float64)
    method = "opencv" if estimator == "ransac" else estimator
    return int(ransac_filter(xs[:, :2], xs[:, 2:], method, RANSAC_THRESHOLD, -p["ratios"].reshape(-1)[mask]).sum())


def settled_by_nn_ratio(p: dict, min_inliers: int, estimator: str) -> np.ndarray | None:
    """The cascade on a dump pair: NN-ratio's mask when :func:`nn_ratio_inliers` reaches ``min_inliers``, else None."""
    return nn_ratio_mask(p) if nn_ratio_inliers(p, estimator) >= min_inliers else None


def evaluate_oracle(pairs: list[dict], estimator: str = "ransac", draws: int = 1) -> list[dict]:
    """Rows of the estimator on the GT-consistent 1-NN matches (``ys < GT_INLIER_THRESHOLD``): what a perfect pruner
    of the 1-NN set hands it, the ceiling of every pruner on these candidates."""
    rows = []
    for p in pairs:
        mask = p["ys"].reshape(-1) < GT_INLIER_THRESHOLD
        eq, et = _pose(p, mask, estimator)
        rows.append({"err_q_ransac": eq, "err_t_ransac": et, **_draws(p, mask, draws, estimator)})
    return rows


def _pose(p: dict, mask: np.ndarray, estimator: str) -> tuple[float, float]:
    """(err_q, err_t) of ``estimator`` on a pair's masked 1-NN matches, ranked by ascending ratio for ``prosac``."""
    xs = p["xs"].reshape(-1, 4)
    return metrics.eval_decompose(xs[:, :2], xs[:, 2:], p["Rs"].reshape(3, 3), p["ts"].reshape(3), mask=mask,
                                  method=estimator, confidence=-p["ratios"].reshape(-1))


def _draws(p: dict, mask: np.ndarray, draws: int, estimator: str = "ransac") -> dict:
    """A baseline's or the oracle's ``ransac_draws`` (the estimator's, PROSAC by ascending ratio) on a pair's masked
    1-NN matches; nothing for one draw."""
    if draws <= 1:
        return {}
    return {"ransac_draws": pose_draws(p["xs"].reshape(-1, 4), p["Rs"].reshape(3, 3), p["ts"].reshape(3), mask,
                                       draws, estimator, -p["ratios"].reshape(-1))}


RECALL_KINDS = ("nn", "wide", "ratio-mutual")


def candidate_recall(pairs: list[dict]) -> dict[str, dict]:
    """For each kind of candidates (nn, wide, ratio-mutual): the share of a pair's GT-consistent 1-NN matches it
    contains (``recall``, averaged over the pairs that have any), candidates and GT-consistent ones per pair, and
    the GT-consistent share of the candidates (``inlier_share``, averaged over pairs). A kind the dump cannot
    select (ratio-mutual without ``ratios1``) is left out."""
    out = {}
    for kind in RECALL_KINDS:
        recall, count, inliers, share = [], [], [], []
        try:
            masks = [candidate_mask(p, kind) for p in pairs]
        except ValueError:
            continue
        for p, mask in zip(pairs, masks):
            gt = p["ys"].reshape(-1) < GT_INLIER_THRESHOLD
            hit = float(np.sum(mask & gt))
            if gt.any():
                recall.append(hit / float(gt.sum()))
            count.append(float(mask.sum()))
            inliers.append(hit)
            share.append(hit / max(float(mask.sum()), 1.0))
        out[kind] = {"recall": float(np.mean(recall)) if recall else 0.0, "pairs": len(recall),
                     "candidates": float(np.mean(count)), "inliers": float(np.mean(inliers)),
                     "inlier_share": float(np.mean(share))}
    return out


def recall_table(stats: dict[str, dict], num_pairs: int) -> str:
    """Markdown table of :func:`candidate_recall`."""
    lines = ["| candidates | per pair | GT-consistent per pair | recall of the GT-consistent 1-NN | GT-consistent share |",
             "|---|---|---|---|---|"]
    for kind, s in stats.items():
        lines.append(f"| {kind} | {s['candidates']:.1f} | {s['inliers']:.1f} | {100 * s['recall']:.2f} | "
                     f"{100 * s['inlier_share']:.2f} |")
    pairs = min((s["pairs"] for s in stats.values()), default=0)
    lines.append(f"\n{num_pairs} pairs ({pairs} with a GT-consistent 1-NN match); recall and share in %.")
    return "\n".join(lines)


ESTIMATOR_LABELS = {"ransac": "RANSAC", "prosac": "PROSAC", "magsac": "MAGSAC"}
"""The estimators the evaluator offers (``--estimator``), as its rows and columns name them."""


def markdown_table(results: list[tuple[str, dict]], num_pairs: int, estimator: str = "ransac",
                   headroom: dict[str, float] | None = None) -> str:
    """Markdown table of summarize() results; '—' where a metric does not apply. The pose columns name the
    ``estimator``; ``headroom`` (a share per method name) adds the "headroom closed" column."""
    est = ESTIMATOR_LABELS[estimator]
    head = (f"| method | precision | recall | F-score | mAP5° {est} | mAP20° {est} | mAP5° no RANSAC | "
            "mAP20° no RANSAC |" + (" headroom closed (mAP5°) |" if headroom is not None else ""))
    lines = [head, "|---" * (8 + (headroom is not None)) + "|"]
    for name, s in results:
        def f(k):
            return f"{100 * s[k]:.2f}" if k in s else "—"
        row = (f"| {name} | {f('precision')} | {f('recall')} | {f('fscore')} | {f('mAP5_ransac')} | "
               f"{f('mAP20_ransac')} | {f('mAP5_noransac')} | {f('mAP20_noransac')} |")
        if headroom is not None:
            row += f" {100 * headroom[name]:.1f} |" if name in headroom else " — |"
        lines.append(row)
    lines.append(f"\n{num_pairs} pairs; values in %." + (f" Pose by {est} (matchers.estimators)."
                                                          if estimator != "ransac" else ""))
    if headroom is not None:
        lines.append(f"Headroom closed: (method − {NN_RATIO_MUTUAL}) / (oracle − {NN_RATIO_MUTUAL}) at mAP5° "
                     f"{est}, in %.")
    return "\n".join(lines)


def draws_table(results: list[tuple[str, dict]], num_pairs: int, estimator: str = "ransac") -> str:
    """Markdown table of the ``estimator``'s draws (``--draws``): mAP5° and mAP20° as mean ± sd over the draws,
    mAP5°'s range, and the headroom closed by the means where the oracle and NN-ratio(0.8, mutual) rows are
    there."""
    rows = [(name, s) for name, s in results if "mAP5_ransac_draws" in s]
    if not rows:
        return ""
    means = [(name, {"mAP5_ransac": float(np.mean(s["mAP5_ransac_draws"]))}) for name, s in rows]
    headroom = headroom_closed(means, estimator)
    k = len(rows[0][1]["mAP5_ransac_draws"])
    est = ESTIMATOR_LABELS[estimator]
    lines = [f"| method | mAP5° {est}, mean ± sd | range | mAP20° {est}, mean ± sd | headroom closed (mean) |",
             "|---|---|---|---|---|"]
    for name, s in rows:
        m5, m20 = 100 * np.asarray(s["mAP5_ransac_draws"]), 100 * np.asarray(s["mAP20_ransac_draws"])
        closed = f"{100 * headroom[name]:.1f}" if name in headroom else "—"
        lines.append(f"| {name} | {m5.mean():.2f} ± {m5.std(ddof=1):.2f} | {m5.min():.2f}–{m5.max():.2f} | "
                     f"{m20.mean():.2f} ± {m20.std(ddof=1):.2f} | {closed} |")
    how = "plain RANSAC" if estimator == "ransac" else est
    lines.append(f"\n{num_pairs} pairs, {k} {est} draws each (draw 0: the table above; draws 1–{k - 1}: USAC's "
                 f"{how} with generator states of their own, matchers.estimators); values in %.")
    return "\n".join(lines)


def headroom_closed(results: list[tuple[str, dict]], estimator: str = "ransac") -> dict[str, float]:
    """Each method's share of the mAP5° gap between NN-ratio(0.8, mutual) and the oracle that it closes; empty
    without both rows or when the oracle is no better."""
    by_name = dict(results)
    base, oracle = (by_name.get(baseline_label(n, estimator)) for n in (NN_RATIO_MUTUAL, ORACLE))
    if base is None or oracle is None or oracle["mAP5_ransac"] <= base["mAP5_ransac"]:
        return {}
    gap = oracle["mAP5_ransac"] - base["mAP5_ransac"]
    return {name: (s["mAP5_ransac"] - base["mAP5_ransac"]) / gap for name, s in results if "mAP5_ransac" in s}


def parse_args(argv=None) -> tuple[argparse.Namespace, dict]:
    """The command's options and its ``--set`` conf values, refusing bad ones with the option's name."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", nargs="*", default=list(MODELS),
                   help=f"pruner presets ({', '.join(PRUNER_PRESETS)}), LeCoT's with an optional :DECISION "
                        "(residual, logit, residual_or_logit), each with an optional @CUT on the network's logit, "
                        "e.g. lecot:logit@1 (several allowed; default: lecot oanet cne)")
    p.add_argument("--weights", nargs="*", default=None, help="one path per --model (default: bundled)")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--max-pairs", type=int, default=None)
    p.add_argument("--no-baselines", action="store_true")
    p.add_argument("--no-ransac", action="store_true")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--seed", type=int, default=0,
                   help="cv2.setRNGSeed before each method (OpenCV 5.1's estimators do not draw from it: "
                        "matchers.estimators)")
    p.add_argument("--workers", type=int, default=1, help="evaluate the methods in this many processes")
    p.add_argument("--candidates", choices=CANDIDATES, default=None,
                   help="give every model these candidates instead of its preset's: every 1-NN correspondence (nn), "
                        f"those that pass hloc's ratio test ({RATIO_THRESHOLD:g}, both ways) and the mutual check "
                        "(ratio-mutual), those up to the loose ratio without the mutual check (wide), or every 1-NN "
                        "correspondence with the ratio-mutual ones kept whatever the network says (union)")
    p.add_argument("--estimator", choices=tuple(ESTIMATOR_LABELS), default="ransac",
                   help="the pose estimator (matchers.estimators): OpenCV RANSAC, or USAC's PROSAC (networks' matches "
                        "sampled by their confidence, the baselines' by ascending ratio) or MAGSAC++")
    p.add_argument("--oracle", action="store_true",
                   help=f"add the row '{ORACLE}' (the estimator on the 1-NN matches with ys < "
                        f"{GT_INLIER_THRESHOLD:g}) and the column 'headroom closed'")
    p.add_argument("--draws", type=int, default=1,
                   help="score each pair's pose K times with RANSAC or PROSAC (draw 0 as without it, then USAC's "
                        "same estimator with generator states of their own) and add a table of mAP as mean ± sd "
                        "over the draws")
    p.add_argument("--candidate-recall", action="store_true",
                   help="also print the share of the GT-consistent 1-NN matches each kind of candidates contains")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a matcher conf value for every --model whose conf has KEY, e.g. prosac_order=mean, "
                        "cascade_inliers=30, max_candidates=1024 (named in its rows)")
    p.add_argument("--compare", metavar="ROW",
                   help="add the table of every row's mAP5° minus this row's (a row name as printed, or its start, "
                        "e.g. 'NN-ratio(0.8, mutual)'), with the 95 %% interval of the paired difference over pairs")
    a = p.parse_args(argv)
    if a.weights and len(a.weights) != len(a.model):
        p.error("give one --weights path per --model")
    try:
        for spec in a.model:
            if parse_model_spec(spec)[0] not in PRUNER_PRESETS:
                raise ValueError(f"--model {spec}: not a pruner preset; choose from {', '.join(PRUNER_PRESETS)}")
        sets = parse_sets(a.set, a.model, "none" if a.no_ransac else a.estimator)
    except ValueError as e:
        p.error(str(e))
    if a.draws < 1 or (a.draws > 1 and (a.estimator not in DRAW_METHODS or a.no_ransac)):
        p.error(f"--draws {a.draws}: a whole number >= 1, above 1 only with --estimator {' or '.join(DRAW_METHODS)}")
    return a, sets


def main(argv=None) -> int:
    a, sets = parse_args(argv)
    try:
        results = run_jobs(a, sets)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return USER_ERROR_EXIT
    pairs = _load_pairs(a.data, a.max_pairs)
    headroom = headroom_closed(results, a.estimator) if a.oracle else None
    print(markdown_table(results, len(pairs), a.estimator, headroom))
    if a.draws > 1:
        print("\n" + draws_table(results, len(pairs), a.estimator))
    if a.candidate_recall:
        print("\n" + recall_table(candidate_recall(pairs), len(pairs)))
    if a.compare:
        reference = next((name for name, _ in results if name == a.compare), None) or next(
            (name for name, _ in results if name.startswith(a.compare)), None)
        if reference is None:
            print(f"error: --compare {a.compare}: no such row; rows: {', '.join(n for n, _ in results)}",
                  file=sys.stderr)
            return USER_ERROR_EXIT
        what = f"mAP5° {ESTIMATOR_LABELS[a.estimator] if not a.no_ransac else 'no RANSAC'}"
        print("\n" + interval_table([(name, np.asarray(s["scores"])) for name, s in results], reference, what))
    return 0


def run_jobs(a: argparse.Namespace, sets: dict) -> list[tuple[str, dict]]:
    """(row name, summary) of every model, baseline and the oracle the options ask for, in that order; a model
    whose weights are absent is left out (said on stderr)."""
    jobs = [(name, a.weights[i] if a.weights else None, sets) for i, name in enumerate(a.model)]
    if not a.no_baselines:
        jobs += [(baseline, None, None) for baseline in BASELINES]
    if a.oracle:
        jobs.append((ORACLE, None, None))
    spec = (str(a.data), a.max_pairs, a.seed, not a.no_ransac, a.threads, a.candidates, a.estimator, a.draws)
    if a.workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(a.workers, mp_context=mp.get_context("spawn")) as ex:
            done = list(ex.map(_run_job, jobs, [spec] * len(jobs)))
    else:
        done = [_run_job(j, spec) for j in jobs]
    return [r for r in done if r is not None]


def _load_pairs(path, max_pairs, candidates: str = "nn"):
    check_candidates(path, candidates)
    pairs = read_pairs(path)
    return pairs[:max_pairs] if max_pairs else pairs


NN_RATIO = f"NN-ratio({RATIO_THRESHOLD:g})"
NN_RATIO_MUTUAL = f"NN-ratio({RATIO_THRESHOLD:g}, mutual)"
BASELINES = {"NN": {}, NN_RATIO: {"ratio": RATIO_THRESHOLD}, NN_RATIO_MUTUAL: {"ratio": RATIO_THRESHOLD, "mutual": True}}
ORACLE = "oracle (GT-consistent 1-NN)"


def baseline_label(name: str, estimator: str = "ransac") -> str:
    """The row name of baseline (or oracle) ``name`` under ``estimator``, e.g. 'NN-ratio(0.8, mutual) + RANSAC'."""
    return f"{name} + {ESTIMATOR_LABELS[estimator]}"


def _run_job(job, spec):
    """One method (network, baseline or oracle) on the dump; returns (name, summary) or None if its weights are
    absent (or, for the mutual NN-ratio baseline, the dump's reverse ratios)."""
    (name, weights, sets), (data, max_pairs, seed, ransac, threads, candidates, estimator, draws) = job, spec
    if threads:
        torch.set_num_threads(threads)
    fixed = name in BASELINES or name == ORACLE
    if fixed:
        needs = "ratio-mutual" if BASELINES.get(name, {}).get("mutual") else "nn"
    else:
        needs = candidates or preset_kind(parse_model_spec(name)[0])
    try:
        pairs = _load_pairs(data, max_pairs, needs)
    except ValueError as e:
        if not fixed:
            raise
        print(f"skipping {name}: {e}", file=sys.stderr)
        return None
    cv2.setRNGSeed(seed)
    t0 = time.time()
    if fixed:
        rows = (evaluate_oracle(pairs, estimator, draws) if name == ORACLE
                else evaluate_baseline(pairs, **BASELINES[name], estimator=estimator, draws=draws))
        name = baseline_label(name, estimator)
    else:
        network_rows = _network_rows(name, weights, sets, pairs, data, ransac, candidates, estimator, draws)
        if network_rows is None:
            return None
        name, rows = network_rows
    label = f"{name} ({Path(weights).name})" if weights else name
    print(f"{label}: {time.time() - t0:.1f} s", file=sys.stderr)
    return label, {**metrics.summarize(rows), "scores": pose_scores(rows, kind="ransac" if ransac else "noransac")}


def _network_rows(spec: str, weights, sets: dict | None, pairs: list[dict], data: str, ransac: bool,
                  candidates: str | None, estimator: str, draws: int) -> tuple[str, list[dict]] | None:
    """(row name, per-pair rows) of the ``--model`` entry ``spec``; None (said on stderr) if its weights are absent.

    Only PROSAC reads a PROSAC order: under another estimator LeCoT ranks by its decision, so that any weights file
    (one without a fitted order, the file of other candidates) can be scored."""
    model, decision, cut = parse_model_spec(spec)
    network = PRESETS[model]["name"]
    order = {"prosac_order": "decision"} if network == "lecot" and estimator != "prosac" else {}
    try:
        matcher = pruner(model, weights, candidates, decision, cut, {**order, **(sets or {})})
    except FileNotFoundError as e:
        print(f"skipping {spec}: {e}", file=sys.stderr)
        return None
    check_side_data(data, matcher.side)
    rows = evaluate_model(matcher, network, pairs, ransac=ransac, candidates=candidates or preset_kind(model),
                          estimator=estimator, draws=draws)
    if candidates == "union":
        spec = f"{spec} ∪ {NN_RATIO_MUTUAL}"
    elif candidates not in (None, preset_kind(model)):
        spec = f"{spec} on {candidates} candidates"
    spec += sets_label(own_sets(network, sets))
    if matcher.conf.get("cascade_inliers"):
        spec += f" (network on {sum(r['network'] for r in rows)} of {len(rows)} pairs)"
    return spec, rows


if __name__ == "__main__":
    raise SystemExit(main())
