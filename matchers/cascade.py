"""What a pruner can leave out: pairs NN-ratio already settles (the cascade) and candidates beyond a cap.

The cascade (``cascade_inliers: T``) first fits the pose to NN-ratio's matches (hloc's rule: ratio 0.8 both ways,
mutual check) with the pruner's own post-step estimator; a pair with at least T inliers is settled and keeps exactly
NN-ratio's matches and scores, and only the others go through the network. The cap (``max_candidates: K``) gives
the network at most the K candidates of a pair with the lowest ratios, so that its cost per pair has a bound.
"""
from __future__ import annotations

import numpy as np
import torch

from .candidates import Candidates, candidate_mask
from .estimators import ransac_filter
from .protocol import RATIO_THRESHOLD


def nn_ratio_matches(candidates: Candidates) -> tuple[torch.Tensor, torch.Tensor]:
    """hloc's NN-ratio output (``matches0``, ``matching_scores0``), both (B, N0), as ``matchers.nearest_neighbor``
    gives it with ``ratio_threshold: 0.8``: -1 where the mutual ratio test fails; scores (similarity + 1) / 2 where
    the forward tests pass."""
    keep = candidate_mask(candidates, RATIO_THRESHOLD, None, mutual_check=True)
    forward = candidate_mask(candidates, RATIO_THRESHOLD, None, mutual_check=False)
    matches0 = torch.where(keep, candidates.matches0, candidates.matches0.new_tensor(-1))
    scores0 = torch.where(forward, (candidates.similarity + 1) / 2, candidates.similarity.new_tensor(0))
    return matches0, scores0


def inlier_counts(matches0: torch.Tensor, ratio0: torch.Tensor, x0: torch.Tensor, x1: torch.Tensor,
                  estimator: str, threshold: float) -> list[int]:
    """Per pair, the inliers of ``estimator`` (:func:`matchers.estimators.ransac_filter`; PROSAC by ascending ratio)
    among the matches ``matches0`` (B, N0) of calibrated points ``x0`` (B, N0, 2) and ``x1`` (B, N1, 2); a pair
    with fewer than 5 matches has 0."""
    counts = []
    for b in range(matches0.shape[0]):
        idx = torch.nonzero(matches0[b] > -1).squeeze(1)
        if len(idx) < 5:
            counts.append(0)
            continue
        p0 = x0[b, idx].double().cpu().numpy()
        p1 = x1[b, matches0[b, idx]].double().cpu().numpy()
        order = -ratio0[b, idx].double().cpu().numpy()
        counts.append(int(np.count_nonzero(ransac_filter(p0, p1, estimator, threshold, order))))
    return counts


def cap_candidates(keep: torch.Tensor, ratio0: torch.Tensor, max_candidates: int | None) -> torch.Tensor:
    """``keep`` (B, N0) with at most ``max_candidates`` candidates a row: those of the lowest ``ratio0``, the lower
    index first among equal ratios; rows within the cap, and every row when it is None, are unchanged."""
    if max_candidates is None or not keep.numel() or int(keep.sum(1).max()) <= max_candidates:
        return keep
    ranked = torch.where(keep, ratio0.float(), torch.full_like(ratio0, float("inf"), dtype=torch.float32))
    order = torch.argsort(ranked, dim=1, stable=True)[:, :max_candidates]
    capped = torch.zeros_like(keep)
    capped.scatter_(1, order, True)
    return capped & keep
