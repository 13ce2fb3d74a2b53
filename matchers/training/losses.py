"""Training losses as released (spec §2, §3, §5.4): LeCoT/CLNet, OANet and CNe.

Every loss takes the network output dict, the batch of :func:`matchers.training.data.collate` and the
iteration, and returns ``(loss, parts)`` where ``parts`` holds detached floats for logging. The geometric
(or essential) term is switched on at ``geo_warmup`` iterations (released: 20000).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from matchers.nets.geometry import episym, essential_from_pose
from matchers.protocol import GT_INLIER_THRESHOLD

GEO_MARGIN = 0.1
EPS = float(np.finfo(float).eps)


def geometric_loss(e_hat: torch.Tensor, virt: torch.Tensor, margin: float = GEO_MARGIN) -> torch.Tensor:
    """mean(min(episym(virtual pts, ê), margin)) over the 400 virtual correspondences (spec §1.5)."""
    e = e_hat.reshape(-1, 9)
    e = e / torch.linalg.norm(e, dim=1, keepdim=True).clamp_min(1e-15)
    d = episym(virt[..., :2], virt[..., 2:], e.reshape(-1, 3, 3))
    return torch.clamp(d, max=margin).mean()


def lecot_classification(logit: torch.Tensor, y: torch.Tensor, th: float = GT_INLIER_THRESHOLD) -> torch.Tensor:
    """CLNet class-balanced BCE with adaptive temperature exp(-|d-th|/th) on positives."""
    is_pos = (y < th).to(logit.dtype)
    is_neg = 1.0 - is_pos
    n_pos = torch.relu(is_pos.sum(1, keepdim=True) - 1) + 1
    n_neg = torch.relu(is_neg.sum(1, keepdim=True) - 1) + 1
    pos_w = torch.clamp(n_neg / n_pos, min=1.0)
    with torch.no_grad():
        weight = torch.where(is_pos > 0, torch.exp(-torch.abs(y - th) / th), torch.ones_like(y))
    return F.binary_cross_entropy_with_logits(weight * logit, is_pos, pos_weight=pos_w)


def lecot_loss(out: dict, batch: dict, step: int, geo_warmup: int = 20000, geo_weight: float = 0.5) -> tuple:
    """Sum of the five classification terms + 0.5 geometric loss on the final ê after warm-up."""
    cls = sum(lecot_classification(lg, y) for lg, y in zip(out["logits"], out["labels"]))
    parts = {"cls": float(cls.detach())}
    loss = cls
    if step >= geo_warmup and "virt" in batch:
        geo = geometric_loss(out["essential"], batch["virt"])
        loss = loss + geo_weight * geo
        parts["geo"] = float(geo.detach())
    return loss, parts


def balanced_logloss(logit: torch.Tensor, y: torch.Tensor, eps: float = 0.0,
                     th: float = GT_INLIER_THRESHOLD) -> torch.Tensor:
    """CNe/OANet balanced log-loss: 0.5 mean over positives + 0.5 mean over negatives, batch mean."""
    is_pos = (y < th).to(logit.dtype)
    is_neg = 1.0 - is_pos
    c = is_pos - is_neg
    if eps:
        ell = -torch.log(torch.sigmoid(c * logit) + eps)
    else:
        ell = -F.logsigmoid(c * logit)
    n_pos = torch.relu(is_pos.sum(1) - 1) + 1
    n_neg = torch.relu(is_neg.sum(1) - 1) + 1
    per = 0.5 * (ell * is_pos).sum(1) / n_pos + 0.5 * (ell * is_neg).sum(1) / n_neg
    return per.mean()


def oanet_loss(out: dict, batch: dict, step: int, geo_warmup: int = 20000, geo_weight: float = 0.5) -> tuple:
    """Per block: balanced log-loss (+eps) and 0.5 geometric loss after warm-up, summed over blocks."""
    y = batch["ys"]
    loss = 0.0
    cls_total, geo_total = 0.0, 0.0
    for lg, e in zip(out["logits"], out["essentials"]):
        cls = balanced_logloss(lg, y, eps=EPS)
        loss = loss + cls
        cls_total += float(cls.detach())
        if step >= geo_warmup and "virt" in batch:
            geo = geometric_loss(e, batch["virt"])
            loss = loss + geo_weight * geo
            geo_total += float(geo.detach())
    parts = {"cls": cls_total}
    if step >= geo_warmup and "virt" in batch:
        parts["geo"] = geo_total
    return loss, parts


def essential_l2(e_hat: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """CNe essential loss: mean(min(|ê - e_gt|², |ê + e_gt|²)) with both unit-norm."""
    e_gt = essential_from_pose(R, t).reshape(-1, 9)
    e_gt = e_gt / torch.linalg.norm(e_gt, dim=1, keepdim=True)
    e = e_hat.reshape(-1, 9)
    e = e / torch.linalg.norm(e, dim=1, keepdim=True).clamp_min(1e-15)
    return torch.minimum(((e - e_gt) ** 2).sum(1), ((e + e_gt) ** 2).sum(1)).mean()


def cne_loss(out: dict, batch: dict, step: int, geo_warmup: int = 20000, geo_weight: float = 0.1) -> tuple:
    """Balanced classification + 0.1 essential L2 after warm-up."""
    cls = balanced_logloss(out["logits"][-1], batch["ys"])
    parts = {"cls": float(cls.detach())}
    loss = cls
    if step >= geo_warmup:
        ess = essential_l2(out["essential"], batch["R"], batch["t"])
        loss = loss + geo_weight * ess
        parts["ess"] = float(ess.detach())
    return loss, parts


LOSSES = {"lecot": lecot_loss, "oanet": oanet_loss, "cne": cne_loss}
