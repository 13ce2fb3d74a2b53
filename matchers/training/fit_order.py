"""Fit LeCoT's ``fitted`` PROSAC order: a logistic regression of GT consistency on the candidates it keeps.

``python -m matchers.training.fit_order --weights outputs/runs/lecot/model_best.pth --data kitti1.h5 temple.h5
--out outputs/weights/lecot_fitted.pth`` runs the matcher (wide candidates, its default decision) over the training dumps,
takes each kept candidate's :data:`matchers.lecot.ORDER_FEATURES` and whether it agrees with the ground truth
(``ys`` < ``GT_INLIER_THRESHOLD``), and fits one linear score with every pair weighing the same. The output is a copy
of the weights file whose ``meta.order_weights`` the matcher reads with ``prosac_order: fitted``; only the score's
order matters to PROSAC, so the intercept is not kept.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tqdm import tqdm

from matchers.lecot import ORDER_FEATURES, order_features
from matchers.nets._checkpoint import _safe_numpy_globals
from matchers.protocol import GT_INLIER_THRESHOLD
from matchers.pruner import WEIGHTS_DIR

from .data import candidate_mask, check_candidates, pair_quantities, read_pairs
from .evaluate import prune_pair, pruner


def kept_features(weights: str | Path, dumps: Sequence[str | Path], decision: str = "residual_or_logit",
                  progress: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features (M, F) in :data:`ORDER_FEATURES` order, labels (M,), pair index (M,)) of every candidate the
    matcher keeps on the wide candidates of ``dumps``; pairs with too few candidates for the network are left out."""
    model = pruner("lecot", weights, decision=decision, sets={"prosac_order": "decision"})
    thr, cut = model.conf["inlier_threshold"], float(model.conf["logit_threshold"])
    feats, labels, owner = [], [], []
    pair_id = 0
    for path in dumps:
        check_candidates(path, "wide")
        for p in tqdm(read_pairs(path), desc=f"fit_order {Path(path).name}", disable=not progress):
            idx = np.nonzero(candidate_mask(p, "wide"))[0]
            if len(idx) < model.net.min_points:
                continue
            quantities = pair_quantities(p, idx)
            pruned = prune_pair(model, p["xs"].reshape(-1, 4)[idx], quantities)
            kept = pruned.inliers[0].numpy()
            f = order_features(pruned.outputs, {k: v[None] for k, v in quantities.items()}, thr, cut)
            feats.append(np.stack([f[k][0].numpy()[kept] for k in ORDER_FEATURES], 1))
            labels.append(p["ys"].reshape(-1)[idx][kept] < GT_INLIER_THRESHOLD)
            owner.append(np.full(int(kept.sum()), pair_id))
            pair_id += 1
    if not feats:
        raise ValueError(f"no pair of {', '.join(map(str, dumps))} has enough wide candidates for LeCoT")
    return np.concatenate(feats), np.concatenate(labels), np.concatenate(owner)


def fit_logistic(x: np.ndarray, y: np.ndarray, weight: np.ndarray, l2: float = 1e-4) -> tuple[np.ndarray, float]:
    """(coefficients (F,) on the raw features, the weighted mean log-loss) of a weighted logistic regression fitted
    on standardized features with an L2 penalty ``l2`` on the coefficients (not the intercept), by L-BFGS."""
    x = np.asarray(x, np.float64)
    mean, sd = x.mean(0), x.std(0)
    sd = np.where(sd > 0, sd, 1.0)
    xs = torch.from_numpy((x - mean) / sd)
    ys = torch.from_numpy(y.astype(np.float64))
    ws = torch.from_numpy(np.asarray(weight, np.float64) / np.mean(weight))
    coef = torch.zeros(x.shape[1], dtype=torch.float64, requires_grad=True)
    bias = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([coef, bias], max_iter=500, tolerance_grad=1e-10, line_search_fn="strong_wolfe")

    def data_loss():
        return (ws * torch.nn.functional.binary_cross_entropy_with_logits(xs @ coef + bias, ys, reduction="none")).mean()

    def loss_fn():
        opt.zero_grad()
        total = data_loss() + l2 * (coef ** 2).sum()
        total.backward()
        return total

    opt.step(loss_fn)
    with torch.no_grad():
        loss = data_loss()
    return coef.detach().numpy() / sd, float(loss)


def write_fitted(weights: str | Path, out: str | Path, order_weights: dict, fit: dict) -> None:
    """A copy of weights file ``weights`` with ``meta.order_weights`` and ``meta.order_fit`` (what it was fitted on)."""
    with torch.serialization.safe_globals(_safe_numpy_globals()):
        obj = torch.load(str(weights), map_location="cpu", weights_only=True)
    if not isinstance(obj, dict) or "state_dict" not in obj:
        raise ValueError(f"{weights}: not an exported weights file ({{'state_dict', 'meta'}}); export it first with "
                         "python -m matchers.training.export")
    meta = dict(obj.get("meta") or {})
    meta.update(order_weights=order_weights, order_fit=fit)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": obj["state_dict"], "meta": meta}, out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", type=Path, default=WEIGHTS_DIR / "lecot.pth",
                   help="an exported LeCoT weights file trained on wide candidates")
    p.add_argument("--data", type=Path, nargs="+", required=True, help="training dumps (format 3), not validation")
    p.add_argument("--out", type=Path, required=True, help="the copy of --weights with meta.order_weights")
    p.add_argument("--l2", type=float, default=1e-4)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    x, y, owner = kept_features(a.weights, a.data, progress=not a.no_progress)
    per_pair = np.bincount(owner)
    coef, loss = fit_logistic(x, y, 1.0 / per_pair[owner], a.l2)
    order_weights = {k: float(c) for k, c in zip(ORDER_FEATURES, coef)}
    fit = {"data": [p.name for p in a.data], "pairs": int(len(per_pair)), "candidates": int(len(y)),
           "consistent": float(y.mean()), "l2": a.l2, "log_loss": loss}
    write_fitted(a.weights, a.out, order_weights, fit)
    print(json.dumps({"order_weights": order_weights, **fit}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
