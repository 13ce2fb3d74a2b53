"""OANet (Zhang et al., ICCV 2019): order-aware network with differentiable pooling; inlier ⇔ logit > 0."""
from __future__ import annotations

import torch

from .nets import OANetNet
from .pruner import PRUNER_CONF, PrunerMatcher


class OANet(PrunerMatcher):
    """``side_info: true`` feeds Lowe's ratio and the mutual flag as two extra channels (OANet's mode 2)."""

    default_conf = {**PRUNER_CONF, "inlier_threshold": 0.0, "side_info": False}
    weights_name = "oanet"

    def build_net(self, conf):
        return OANetNet(side_channels=2 if conf["side_info"] else 0)

    def load_net(self, path, conf):
        return OANetNet.load_official(path, side_channels=2 if conf["side_info"] else 0)

    def net_inputs(self, xs, ratio, mutual):
        if not self.conf["side_info"]:
            return {"xs": xs}
        if ratio is None or mutual is None:
            raise ValueError("oanet.side_info: true needs each correspondence's ratio and mutual flag")
        return {"xs": xs, "sides": torch.stack([ratio, mutual.float()], dim=-1)}

    def decide(self, out):
        logits = out["logits"][-1].float()
        return logits > self.conf["inlier_threshold"], torch.sigmoid(logits)

    def score(self, out):
        return out["logits"][-1].float()
