"""Nearest-neighbour matching with hloc's exact semantics (ratio / distance on L2, mutual check)."""
from __future__ import annotations

import torch

from .base import BaseModel, ConfigError
from .candidates import candidate_mask, nearest_neighbors


class NearestNeighbor(BaseModel):
    """hloc's ``nearest_neighbor`` matcher: the candidates of :func:`matchers.candidates.candidate_mask`.

    ``matching_scores0`` are hloc's: (similarity + 1) / 2 where the forward tests pass, whatever the mutual check.
    """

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
        c = nearest_neighbors(d0, d1)
        ratio, distance = self.conf["ratio_threshold"], self.conf["distance_threshold"]
        forward = candidate_mask(c, ratio, distance, mutual_check=False)
        keep = candidate_mask(c, ratio, distance, self.conf["do_mutual_check"])
        matches0 = torch.where(keep, c.matches0, c.matches0.new_tensor(-1))
        scores0 = torch.where(forward, (c.similarity + 1) / 2, c.similarity.new_tensor(0))
        return {"matches0": matches0, "matching_scores0": scores0}
