"""Evaluate pruners and baselines on an OANet-format dump by the OANet protocol (spec §6).

``python -m matchers.training.evaluate --model lecot oanet cne --data castle.h5`` prints one markdown row per
method: precision/recall/F-score against ``ys < 1e-4`` and mAP5°/mAP20° with and without RANSAC, plus the
baselines NN + RANSAC, NN-ratio(0.8) + RANSAC and NN-ratio(0.8, mutual) + RANSAC in the same run. ``lecot:logit``
and ``lecot:residual_or_logit`` evaluate LeCoT with the matcher's other inlier decisions (``matchers.lecot``); plain
``lecot`` is the paper's rule. ``--candidates ratio-mutual`` feeds the networks only the correspondences that pass
the ratio test (0.8) and the mutual check, as the localization configs' pre-filter does; recall is still counted
against every ground-truth inlier of the 1-NN set, and a pair with fewer candidates than the network accepts keeps
them all (the matcher's ``small_input: nn``). ``--candidates union`` runs the networks on every 1-NN match and also keeps
the NN-ratio (0.8, mutual) matches whatever they decide (measured, not a matcher option: ``docs/results.md``).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from . import metrics
from .data import CANDIDATES, RATIO, candidate_mask, read_pairs

MODELS = ("lecot", "oanet", "cne")


def build_model(name: str) -> torch.nn.Module:
    """A fresh network by name (OANet without side channels, as trained here)."""
    from matchers.nets import CNeNet, LeCoTNet, OANetNet

    if name == "lecot":
        return LeCoTNet()
    if name == "oanet":
        return OANetNet(side_channels=0)
    if name == "cne":
        return CNeNet()
    raise ValueError(f"unknown model '{name}'; choose from {', '.join(MODELS)}")


def load_model(name: str, weights: str | Path | None = None, candidates: str = "nn") -> torch.nn.Module:
    """Load a training checkpoint, or the bundled fp16 weights selected for ``candidates``, as float32."""
    from matchers.pruner import bundled_weights
    path = Path(weights) if weights else bundled_weights(name, "ratio-mutual" if candidates == "ratio-mutual" else "nn")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    state = ckpt.get("state_dict", ckpt) if isinstance(ckpt, dict) else ckpt
    state = {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in state.items()}
    from matchers.nets import CNeNet, LeCoTNet, OANetNet

    if name == "lecot":
        net = LeCoTNet.load_official({"state_dict": state})
    elif name == "oanet":
        net = OANetNet.load_official({"state_dict": state})
    elif name == "cne":
        net = CNeNet()
        net.load_state_dict(state, strict=True)
    else:
        raise ValueError(f"unknown model '{name}'")
    return net.eval()


@torch.no_grad()
def predict(net: torch.nn.Module, name: str, xs: np.ndarray, decision: str = "residual") -> dict:
    """Run one pair (N,4): inlier mask by the official rule (LeCoT: or ``decision``), ê, and scores for the
    non-RANSAC decomposition."""
    x = torch.from_numpy(np.ascontiguousarray(xs, np.float32))[None, None]
    out = net(x)
    E = out["essential"][0].double().numpy()
    if name == "lecot":
        res = out["residuals"][0].double().numpy()
        mask = res < metrics.OBJ_GEOD_TH
        if decision != "residual":
            by_logit = out["logits"][1][0].double().numpy() > 0
            mask = by_logit if decision == "logit" else mask | by_logit
            return {"mask": mask, "E": E, "scores": res, "ascending": True}
        return {"mask": mask, "ransac_mask": res < min(metrics.OBJ_GEOD_TH, float(res.max())),
                "E": E, "scores": res, "ascending": True}
    logit = out["logits"][-1][0].double().numpy()
    return {"mask": logit > 0, "ransac_mask": logit >= max(0.0, float(logit.min())), "E": E,
            "scores": logit, "ascending": False}


def evaluate_model(net, name: str, pairs: list[dict], ransac: bool = True, max_corr: int | None = None,
                   rng: np.random.Generator | None = None, decision: str = "residual",
                   candidates: str = "nn") -> list[dict]:
    """Per-pair rows (prec, rec, err_q/err_t with and without RANSAC) of one network."""
    rows = []
    for p in pairs:
        xs_all, ys_all = p["xs"].reshape(-1, 4), p["ys"].reshape(-1)
        idx = np.nonzero(candidate_mask(p, candidates))[0]
        if max_corr and len(idx) > max_corr:
            idx = idx[np.sort((rng or np.random.default_rng(0)).choice(len(idx), max_corr, replace=False))]
        xs, ys = xs_all[idx], ys_all[idx]
        dR, dt = p["Rs"].reshape(3, 3), p["ts"].reshape(3)
        if len(xs) >= net.min_points:
            pr = predict(net, name, xs, decision)
        else:
            pr = {"mask": np.ones(len(xs), bool), "E": None}
        if candidates == "union":
            also = candidate_mask(p, "ratio-mutual")[idx]
            pr = {**pr, "mask": pr["mask"] | also, "ransac_mask": pr.get("ransac_mask", pr["mask"]) | also}
        if candidates in ("nn", "union"):
            prec, rec = metrics.precision_recall(pr["mask"], ys)
        else:
            tp = float(np.sum(pr["mask"] & (ys < metrics.OBJ_GEOD_TH)))
            prec = tp / max(float(pr["mask"].sum()), 1.0)
            rec = tp / max(float(np.sum(ys_all < metrics.OBJ_GEOD_TH)), 1.0)
        row = {"prec": prec, "rec": rec}
        if pr["E"] is None:
            row.update(err_q_noransac=metrics.FAIL[0], err_t_noransac=metrics.FAIL[1])
        else:
            eq, et = metrics.eval_nondecompose(xs[:, :2], xs[:, 2:], pr["E"], dR, dt, pr["scores"], pr["ascending"])
            row.update(err_q_noransac=eq, err_t_noransac=et)
        if ransac:
            m = pr.get("ransac_mask", pr["mask"])
            eq, et = metrics.eval_decompose(xs[:, :2], xs[:, 2:], dR, dt, mask=m)
            row.update(err_q_ransac=eq, err_t_ransac=et)
        rows.append(row)
    return rows


def evaluate_baseline(pairs: list[dict], ratio: float | None = None, mutual: bool = False) -> list[dict]:
    """NN (+ ratio test, + mutual check) + RANSAC rows; the mask is all correspondences, those with
    ``ratio d1/d2 < ratio``, and of those the mutual nearest neighbours."""
    rows = []
    for p in pairs:
        xs = p["xs"].reshape(-1, 4)
        ys = p["ys"].reshape(-1)
        mask = np.ones(len(xs), bool) if ratio is None else p["ratios"].reshape(-1) <= ratio
        if mutual:
            mask &= p["mutuals"].reshape(-1) > 0.5
        prec, rec = metrics.precision_recall(mask, ys)
        eq, et = metrics.eval_decompose(xs[:, :2], xs[:, 2:], p["Rs"].reshape(3, 3), p["ts"].reshape(3), mask=mask)
        rows.append({"prec": prec, "rec": rec, "err_q_ransac": eq, "err_t_ransac": et})
    return rows


def markdown_table(results: list[tuple[str, dict]], num_pairs: int) -> str:
    """Markdown table of summarize() results; '—' where a metric does not apply."""
    head = ("| method | precision | recall | F-score | mAP5° RANSAC | mAP20° RANSAC | mAP5° no RANSAC | "
            "mAP20° no RANSAC |\n|---|---|---|---|---|---|---|---|")
    lines = [head]
    for name, s in results:
        def f(k):
            return f"{100 * s[k]:.2f}" if k in s else "—"
        lines.append(f"| {name} | {f('precision')} | {f('recall')} | {f('fscore')} | {f('mAP5_ransac')} | "
                     f"{f('mAP20_ransac')} | {f('mAP5_noransac')} | {f('mAP20_noransac')} |")
    lines.append(f"\n{num_pairs} pairs; values in %.")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", nargs="*", default=list(MODELS),
                   help="lecot, oanet, cne, lecot:logit, lecot:residual_or_logit (several allowed)")
    p.add_argument("--weights", nargs="*", default=None, help="one path per --model (default: bundled)")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--max-pairs", type=int, default=None)
    p.add_argument("--no-baselines", action="store_true")
    p.add_argument("--no-ransac", action="store_true")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--seed", type=int, default=0, help="cv2 RNG seed for RANSAC")
    p.add_argument("--workers", type=int, default=1, help="evaluate the methods in this many processes")
    p.add_argument("--candidates", choices=CANDIDATES, default="nn",
                   help="what the networks see: every 1-NN correspondence (nn, the OANet protocol), only those that "
                        "pass ratio 0.8 and the mutual check (ratio-mutual), or every 1-NN correspondence with the "
                        "ratio-mutual ones kept whatever the network says (union)")
    a = p.parse_args(argv)
    if a.weights and len(a.weights) != len(a.model):
        p.error("give one --weights path per --model")
    jobs = [(name, a.weights[i] if a.weights else None) for i, name in enumerate(a.model)]
    if not a.no_baselines:
        jobs += [("NN + RANSAC", None), ("NN-ratio(0.8) + RANSAC", None), ("NN-ratio(0.8, mutual) + RANSAC", None)]
    spec = (str(a.data), a.max_pairs, a.seed, not a.no_ransac, a.threads, a.candidates)
    if a.workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(a.workers, mp_context=mp.get_context("spawn")) as ex:
            done = list(ex.map(_run_job, jobs, [spec] * len(jobs)))
    else:
        done = [_run_job(j, spec) for j in jobs]
    results = [r for r in done if r is not None]
    print(markdown_table(results, len(_load_pairs(a.data, a.max_pairs))))
    return 0


def _load_pairs(path, max_pairs):
    pairs = read_pairs(path)
    return pairs[:max_pairs] if max_pairs else pairs


def _run_job(job, spec):
    """One method (network or baseline) on the dump; returns (name, summary) or None if its weights are absent."""
    (name, weights), (data, max_pairs, seed, ransac, threads, candidates) = job, spec
    if threads:
        torch.set_num_threads(threads)
    pairs = _load_pairs(data, max_pairs)
    cv2.setRNGSeed(seed)
    t0 = time.time()
    if name == "NN + RANSAC":
        rows = evaluate_baseline(pairs)
    elif name == "NN-ratio(0.8) + RANSAC":
        rows = evaluate_baseline(pairs, RATIO)
    elif name == "NN-ratio(0.8, mutual) + RANSAC":
        rows = evaluate_baseline(pairs, RATIO, mutual=True)
    else:
        model, _, decision = name.partition(":")
        try:
            net = load_model(model, weights, candidates)
        except FileNotFoundError as e:
            print(f"skipping {name}: {e}", file=sys.stderr)
            return None
        rows = evaluate_model(net, model, pairs, ransac=ransac, decision=decision or "residual", candidates=candidates)
        if candidates == "ratio-mutual":
            name = f"{name} on NN-ratio(0.8, mutual) candidates"
        elif candidates == "union":
            name = f"{name} ∪ NN-ratio(0.8, mutual)"
    label = f"{name} ({Path(weights).name})" if weights else name
    print(f"{label}: {time.time() - t0:.1f} s", file=sys.stderr)
    return label, metrics.summarize(rows)


if __name__ == "__main__":
    raise SystemExit(main())
