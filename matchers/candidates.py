"""The one definition of nearest-neighbour candidates, used by the NN matcher, every pruner, the training dumps,
the evaluator and viz.

:func:`nearest_neighbors` gives every keypoint of image 0 its 1-NN in image 1 with what a pruner may use as side
information: its own ratio (best / second-best L2 distance), the ratio of that neighbour in the other direction,
the mutual flag and the cosine similarity. :func:`candidate_mask` then applies hloc's ``nearest_neighbor`` rule:
the ratio test on ``ratio0`` (and, with the mutual check, on ``ratio1``, as hloc runs ``find_nn`` both ways),
the distance threshold, the mutual check. The NN matcher's ``matches0`` are exactly the candidates it keeps.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .protocol import RATIO_THRESHOLD


@dataclass
class Candidates:
    """The 1-NN of every keypoint of image 0 in image 1, with its side information; every field is (B, N0).

    Distances are L2 between unit descriptors, kept squared (d² = 2 - 2 sim) as hloc compares them, so that
    :func:`candidate_mask` reproduces hloc's decisions to the bit.
    """

    matches0: Tensor
    """int64: index in image 1 of the nearest neighbour (valid for every keypoint)."""
    similarity: Tensor
    """float32: cosine similarity of the keypoint and its neighbour."""
    sq_dist0: Tensor
    """float32 (B, N0, 2): squared distances of the keypoint to its best and second-best neighbour in image 1
    (second = inf when image 1 has one keypoint)."""
    sq_dist1: Tensor
    """float32 (B, N0, 2): the same for the neighbour ``matches0`` looking back into image 0."""
    mutual: Tensor
    """bool: the keypoint is its neighbour's nearest neighbour too."""

    @property
    def ratio0(self) -> Tensor:
        """d1 / d2 of the keypoint (Lowe's ratio, as OANet's and NG-RANSAC's side input); 0 without a second."""
        return _ratio(self.sq_dist0)

    @property
    def ratio1(self) -> Tensor:
        """d1 / d2 of the neighbour in the other direction; 0 without a second."""
        return _ratio(self.sq_dist1)

    @property
    def distance(self) -> Tensor:
        """L2 distance of each keypoint to its neighbour."""
        return torch.sqrt(self.sq_dist0[..., 0])


def _ratio(sq_dist: Tensor) -> Tensor:
    # a similarity rounded above 1 gives a slightly negative squared distance: the distance is 0, not NaN
    dist = torch.sqrt(sq_dist.clamp(min=0))
    ratio = dist[..., 0] / dist[..., 1].clamp(min=1e-12)
    return torch.where(torch.isinf(sq_dist[..., 1]), torch.zeros_like(ratio), ratio)


def descriptor_similarity(desc0: Tensor, desc1: Tensor) -> Tensor:
    """Cosine similarity (B, N0, N1) of descriptors stored (B, D, N) as in hloc's features files."""
    return torch.einsum("bdn,bdm->bnm", desc0.float(), desc1.float())


def _top2(sim: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Best index, best and second-best similarity along the last dim (second = -inf when there is one)."""
    k = min(2, sim.shape[-1])
    top, idx = sim.topk(k, dim=-1)
    second = top[..., 1] if k == 2 else torch.full_like(top[..., 0], -float("inf"))
    return idx[..., 0], top[..., 0], second


def _sq_dist(best: Tensor, second: Tensor) -> Tensor:
    return torch.stack([2 * (1 - best), 2 * (1 - second)], dim=-1)


def nearest_neighbors(desc0: Tensor, desc1: Tensor, block: int = 1024) -> Candidates:
    """Candidates of image 0 in image 1 from descriptors (B, D, N0) and (B, D, N1); both images need a keypoint.

    The similarity is computed ``block`` rows at a time and reduced to the top two of every row and every
    column, so memory grows with ``block`` × N1, not N0 × N1.
    """
    b, n0, n1 = desc0.shape[0], desc0.shape[-1], desc1.shape[-1]
    if n0 == 0 or n1 == 0:
        raise ValueError(f"nearest_neighbors needs keypoints in both images, got {n0} and {n1}")
    device = desc0.device
    nn0 = torch.empty((b, n0), dtype=torch.long, device=device)
    best0 = torch.empty((b, n0), device=device)
    second0 = torch.empty((b, n0), device=device)
    col_best = torch.full((b, n1), -float("inf"), device=device)
    col_second = torch.full((b, n1), -float("inf"), device=device)
    col_arg = torch.zeros((b, n1), dtype=torch.long, device=device)
    for start in range(0, n0, block):
        sim = descriptor_similarity(desc0[..., start:start + block], desc1)
        stop = start + sim.shape[1]
        nn0[:, start:stop], best0[:, start:stop], second0[:, start:stop] = _top2(sim)
        arg, best, second = _top2(sim.transpose(1, 2))
        # the running top two of every column, merged with this block's (earlier rows win ties)
        new_best = best > col_best
        col_second = torch.where(new_best, torch.maximum(col_best, second), torch.maximum(col_second, best))
        col_arg = torch.where(new_best, arg + start, col_arg)
        col_best = torch.where(new_best, best, col_best)
    mutual = torch.gather(col_arg, 1, nn0) == torch.arange(n0, device=device)[None]
    back = _sq_dist(torch.gather(col_best, 1, nn0), torch.gather(col_second, 1, nn0))
    return Candidates(matches0=nn0, similarity=best0, sq_dist0=_sq_dist(best0, second0), sq_dist1=back,
                      mutual=mutual)


def candidate_mask(candidates: Candidates, ratio_threshold: float | None = None,
                   distance_threshold: float | None = None, mutual_check: bool = True) -> Tensor:
    """Which candidates hloc's ``nearest_neighbor`` matcher keeps under these thresholds, (B, N0) bool.

    hloc runs its ratio and distance tests in each direction and keeps a match only if both directions agree,
    so with the mutual check the neighbour's own ratio (``ratio1``) must pass too. As in hloc, an image with a
    single keypoint turns the ratio test off in both directions.
    """
    keep = torch.ones_like(candidates.mutual)
    single = torch.isinf(candidates.sq_dist0[..., 1]) | torch.isinf(candidates.sq_dist1[..., 1])
    sides = (candidates.sq_dist0, candidates.sq_dist1) if mutual_check else (candidates.sq_dist0,)
    for sq in sides:
        if ratio_threshold:
            keep &= (sq[..., 0] <= (ratio_threshold ** 2) * sq[..., 1]) | single
        if distance_threshold:
            keep &= sq[..., 0] <= distance_threshold ** 2
    if mutual_check:
        keep &= candidates.mutual
    return keep


def stored_candidate_mask(ratio0: np.ndarray, mutual: np.ndarray, ratio1: np.ndarray | None = None,
                          ratio_threshold: float | None = RATIO_THRESHOLD, mutual_check: bool = True) -> np.ndarray:
    """:func:`candidate_mask` without a distance threshold, on side information stored per candidate (a dump's
    ``ratios``, ``ratios1``, ``mutuals``): ``ratio0 <= ratio_threshold`` and, with the mutual check, the mutual
    flag and ``ratio1 <= ratio_threshold``; a stored ratio of 0 (no second neighbour) always passes.

    Stored ratios are float32 quotients of distances where :func:`candidate_mask` compares squared distances,
    so the two agree on every candidate except one whose ratio lies within float rounding of the threshold.
    """
    keep = np.ones(np.shape(ratio0), bool)
    sides = (ratio0, ratio1) if mutual_check else (ratio0,)
    if mutual_check and ratio_threshold and ratio1 is None:
        raise ValueError("the ratio test with the mutual check needs the neighbours' own ratios (ratio1)")
    if ratio_threshold:
        for ratio in sides:
            keep &= np.asarray(ratio).reshape(keep.shape) <= ratio_threshold
    if mutual_check:
        keep &= np.asarray(mutual).reshape(keep.shape) > 0.5
    return keep
