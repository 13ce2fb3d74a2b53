"""Nearest-neighbour matching with hloc's exact semantics (ratio / distance on L2, mutual check)."""
from __future__ import annotations

import torch

from .base import BaseModel, ConfigError


def find_nn(sim: torch.Tensor, ratio_threshold: float | None, distance_threshold: float | None):
    """Best match of every row of ``sim`` (B, N, M) (cosine similarity of unit descriptors).

    Returns ``matches`` (B, N) with -1 where a threshold rejects, and ``scores`` (B, N) = (sim + 1) / 2.
    Thresholds act on the L2 distance, d² = 2 (1 - sim): ratio r keeps d1 <= r d2 (hloc's ``find_nn``).
    """
    sim_nn, ind_nn = sim.topk(2 if ratio_threshold else 1, dim=-1, largest=True)
    dist_nn = 2 * (1 - sim_nn)
    mask = torch.ones(ind_nn.shape[:-1], dtype=torch.bool, device=sim.device)
    if ratio_threshold:
        mask &= dist_nn[..., 0] <= (ratio_threshold ** 2) * dist_nn[..., 1]
    if distance_threshold:
        mask &= dist_nn[..., 0] <= distance_threshold ** 2
    matches = torch.where(mask, ind_nn[..., 0], ind_nn.new_tensor(-1))
    scores = torch.where(mask, (sim_nn[..., 0] + 1) / 2, sim_nn.new_tensor(0))
    return matches, scores


def mutual_check(m0: torch.Tensor, m1: torch.Tensor) -> torch.Tensor:
    """Keep i -> m0[i] only if m1[m0[i]] == i."""
    inds0 = torch.arange(m0.shape[-1], device=m0.device)
    loop = torch.gather(m1, -1, torch.where(m0 > -1, m0, m0.new_tensor(0)))
    ok = (m0 > -1) & (inds0 == loop)
    return torch.where(ok, m0, m0.new_tensor(-1))


def descriptor_similarity(desc0: torch.Tensor, desc1: torch.Tensor) -> torch.Tensor:
    """Cosine similarity (B, N, M) of descriptors stored (B, D, N) as in hloc's features files."""
    return torch.einsum("bdn,bdm->bnm", desc0.float(), desc1.float())


class NearestNeighbor(BaseModel):
    """hloc's ``nearest_neighbor`` matcher."""

    default_conf = {"ratio_threshold": None, "distance_threshold": None, "do_mutual_check": True}
    required_inputs = ["descriptors0", "descriptors1"]

    def _init(self, conf):
        for key in ("ratio_threshold", "distance_threshold"):
            value = conf[key]
            if value is not None and not (isinstance(value, (int, float)) and 0 < value <= 2):
                raise ConfigError(f"nearest_neighbor.{key} must be null or in (0, 2], got {value!r}")

    def _forward(self, data):
        d0, d1 = data["descriptors0"], data["descriptors1"]
        b, n0, n1 = d0.shape[0], d0.shape[-1], d1.shape[-1]
        if n0 == 0 or n1 == 0:
            return {"matches0": torch.full((b, n0), -1, dtype=torch.long, device=d0.device),
                    "matching_scores0": torch.zeros((b, n0), device=d0.device)}
        ratio = self.conf["ratio_threshold"]
        if n0 == 1 or n1 == 1:
            ratio = None
        sim = descriptor_similarity(d0, d1)
        matches0, scores0 = find_nn(sim, ratio, self.conf["distance_threshold"])
        if self.conf["do_mutual_check"]:
            matches1, _ = find_nn(sim.transpose(1, 2), ratio, self.conf["distance_threshold"])
            matches0 = mutual_check(matches0, matches1)
        return {"matches0": matches0, "matching_scores0": scores0}
