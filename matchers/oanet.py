"""OANet (Zhang et al., ICCV 2019): order-aware network with differentiable pooling; inlier ⇔ logit > cut
(``inlier_threshold``, 0 by default)."""
from __future__ import annotations

import torch

from .nets import OANetNet
from .nets._checkpoint import read_checkpoint
from .pruner import PRUNER_CONF, PrunerMatcher, checked_sides

OFFICIAL_SIDE = ("ratio", "mutual")
"""The cues of OANet's official side-information mode, in its channel order."""


def official_side_channels(path) -> int:
    """Side channels of an OANet checkpoint, read from its first conv."""
    state, _ = read_checkpoint(path)
    first = state.get("weights_init.conv1.weight")
    return int(first.shape[1]) - 4 if first is not None else 0


class OANet(PrunerMatcher):
    """``side: [ratio, mutual]`` is OANet's official side information (``use_ratio=2, use_mutual=2``), the layout
    of its side-information checkpoints; a file that records no ``meta.side`` but has two side channels is
    read as that."""

    default_conf = {**PRUNER_CONF, "inlier_threshold": 0.0}
    weights_name = "oanet"

    def resolve_side(self, conf, path):
        side = super().resolve_side(conf, path)
        if conf["side"] is None and not side and path is not None and official_side_channels(path) == 2:
            return OFFICIAL_SIDE
        return side

    def build_net(self, conf, side_channels):
        return OANetNet(side_channels=side_channels)

    def load_net(self, path, conf, side_channels):
        return checked_sides(OANetNet.load_official(path), side_channels, path)

    def decide(self, out):
        logits, cut = out["logits"][-1].float(), float(self.conf["inlier_threshold"])
        return logits > cut, torch.sigmoid(logits - cut)

    def score(self, out):
        return out["logits"][-1].float()
