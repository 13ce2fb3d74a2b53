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


CANDIDATE_RULE = "hloc-mutual-ratio-both-directions"
"""Names the rule :func:`candidate_mask` applies. A pruner's matches file records it (``match.matcher_identity``),
so matches made under an earlier rule (the ratio test of the first image only) are never taken for these."""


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


ROW_CHUNK, COLUMN_CHUNK = 256, 16
"""Elements per chunk whose maxima locate the top two: long along a contiguous row (a cheap vectorized maximum),
short down a column (the best chunk's elements are read with a stride)."""


def _finish(win: Tensor, dim: int, start: Tensor, other: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Index, best and second best from the best chunk ``win`` (its first element at ``start``) and ``other``, the
    maximum of every other chunk."""
    best, pos = win.max(dim, keepdim=True)
    inside = win.scatter_(dim, pos, -float("inf")).amax(dim)
    return start + pos.squeeze(dim), best.squeeze(dim), torch.maximum(inside, other)


def _row_top2(x: Tensor, chunk: int) -> tuple[Tensor, Tensor, Tensor]:
    """Best index, best and second-best value of every row of a contiguous (R, G * chunk) ``x``.

    One vectorized pass takes the maximum of every ``chunk`` consecutive elements; the top two lie in the best chunk
    and the maximum of the second-best one, so only the best chunk is read again. Values are exact (a maximum rounds
    nothing); a tie goes to the lowest index, as ``torch.max`` does (``topk``'s order of ties is unspecified).
    """
    rows, n = x.shape
    cmax = x.view(rows, n // chunk, chunk).amax(-1)
    group = cmax.argmax(-1, keepdim=True)
    other = cmax.scatter_(-1, group, -float("inf")).amax(-1)
    first = torch.arange(0, rows * n, n, device=x.device)
    win = x.view(-1, chunk).index_select(0, first // chunk + group[:, 0])
    return _finish(win, 1, group[:, 0] * chunk, other)


def _column_top2(x: Tensor, chunk: int) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`_row_top2` down the columns of a contiguous (G * chunk, N) ``x``: the chunks' maxima are taken across
    whole rows, and the best chunk of every column is read with ``take``, column index innermost."""
    n_rows, n = x.shape
    cmax = x.view(n_rows // chunk, chunk, n).amax(1)
    group = cmax.argmax(0)
    other = cmax.scatter_(0, group[None], -float("inf")).amax(0)
    start = group * chunk
    columns = torch.arange(n, device=x.device)
    offsets = (start * n + columns)[None] + torch.arange(0, chunk * n, n, device=x.device)[:, None]
    return _finish(torch.take(x, offsets), 0, start, other)


def _sq_dist(best: Tensor, second: Tensor) -> Tensor:
    return torch.stack([2 * (1 - best), 2 * (1 - second)], dim=-1)


def _merge_columns(col: list[Tensor], arg: Tensor, best: Tensor, second: Tensor) -> None:
    """Fold a block's top two of every column into the running ``col`` = [arg, best, second] (earlier rows win ties)."""
    new_best = best > col[1]
    col[2] = torch.where(new_best, torch.maximum(col[1], second), torch.maximum(col[2], best))
    col[0] = torch.where(new_best, arg, col[0])
    col[1] = torch.where(new_best, best, col[1])


def _padded(desc: Tensor, multiple: int) -> Tensor:
    """(N, D) rows of the (D, N) descriptors, zero rows appended up to a multiple of ``multiple``."""
    n = desc.shape[-1]
    out = desc.new_zeros((-(-n // multiple) * multiple, desc.shape[0]))
    out[:n] = desc.t()
    return out


def _one_pair(desc0: Tensor, desc1: Tensor, block: int) -> tuple[Tensor, ...]:
    """Row top two (arg, best, second) and column top two of the similarity of (D, N0) and (D, N1) descriptors.

    Both sides are padded to whole chunks; the padded similarities are set to -inf, so they never win and give the
    second best -inf when an image has a single keypoint.
    """
    n0, n1 = desc0.shape[-1], desc1.shape[-1]
    rows, right = _padded(desc0, COLUMN_CHUNK), _padded(desc1, ROW_CHUNK).t()
    m0, m1, dev = rows.shape[0], right.shape[1], desc0.device
    block = min(-(-block // COLUMN_CHUNK) * COLUMN_CHUNK, m0)
    row = [torch.empty(m0, dtype=torch.long, device=dev), torch.empty(m0, device=dev), torch.empty(m0, device=dev)]
    col = [torch.zeros(m1, dtype=torch.long, device=dev), torch.full((m1,), -float("inf"), device=dev),
           torch.full((m1,), -float("inf"), device=dev)]
    buffer = torch.empty((block, m1), device=dev)
    for start in range(0, m0, block):
        stop = min(start + block, m0)
        sim = torch.mm(rows[start:stop], right, out=buffer[:stop - start])
        sim[:, n1:] = -float("inf")
        sim[max(n0 - start, 0):] = -float("inf")
        for out, value in zip(row, _row_top2(sim, ROW_CHUNK)):
            out[start:stop] = value
        arg, best, second = _column_top2(sim, COLUMN_CHUNK)
        _merge_columns(col, arg + start, best, second)
    return (*(r[:n0] for r in row), *(c[:n1] for c in col))


def nearest_neighbors(desc0: Tensor, desc1: Tensor, block: int = 1024) -> Candidates:
    """Candidates of image 0 in image 1 from descriptors (B, D, N0) and (B, D, N1); both images need a keypoint.

    The similarity is computed ``block`` rows at a time (rounded up to a multiple of ``COLUMN_CHUNK``) into one
    reused buffer and reduced to the top two of every row and every column, so memory grows with ``block`` x N1,
    not N0 x N1, and the matrix is written once and read about twice, from cache. The values are those of the
    full-matrix ``topk`` (maxima are exact); a tie goes to the lowest index of image 1 for a row and of image 0
    for a column.
    """
    n0, n1 = desc0.shape[-1], desc1.shape[-1]
    if n0 == 0 or n1 == 0:
        raise ValueError(f"nearest_neighbors needs keypoints in both images, got {n0} and {n1}")
    pairs = [_one_pair(d0, d1, block) for d0, d1 in zip(desc0.float(), desc1.float())]
    nn0, best0, second0, col_arg, col_best, col_second = (torch.stack(t) for t in zip(*pairs))
    mutual = torch.gather(col_arg, 1, nn0) == torch.arange(n0, device=desc0.device)[None]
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
