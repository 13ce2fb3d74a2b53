"""CNe (Yi et al., CVPR 2018): context-normalized ResNet classifier; inlier ⇔ logit > 0."""
from __future__ import annotations

import torch

from .nets import CNeNet
from .nets._checkpoint import load_strict, read_checkpoint
from .pruner import PRUNER_CONF, PrunerMatcher


class CNe(PrunerMatcher):
    default_conf = {**PRUNER_CONF, "inlier_threshold": 0.0}
    weights_name = "cne"

    def build_net(self, conf, side_channels):
        return CNeNet(side_channels=side_channels)

    def load_net(self, path, conf, side_channels):
        state, source = read_checkpoint(path)
        net = CNeNet(side_channels=side_channels)
        load_strict(net, state, source)
        return net

    def decide(self, out):
        logits = out["logits"][-1].float()
        return logits > self.conf["inlier_threshold"], torch.sigmoid(logits)

    def score(self, out):
        return out["logits"][-1].float()
