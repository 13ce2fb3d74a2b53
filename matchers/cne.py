"""CNe (Yi et al., CVPR 2018): context-normalized ResNet classifier; inlier ⇔ logit > 0.

``weights`` may also be one of NG-RANSAC's released guidance networks (Brachmann and Rother, ICCV 2019; BSD
3-Clause, ``matchers.nets.ngransac``), a CNe with the ratio as side input: a ``.net`` file, told by its keys, or a
name of ``NAMED_WEIGHTS`` (``ngransac-rs-r1.00`` …). Such a network forces ``side: [ratio]``. Its output is a
log sampling probability, so ``inlier_threshold`` cuts ``log p + log N`` (0 = the uniform probability), by default
at ``NGRANSAC_CUT``, chosen on a validation set; its confidence keeps the probability order.
"""
from __future__ import annotations

import torch

from .base import ConfigError
from .nets import CNeNet
from .nets._checkpoint import load_strict, read_checkpoint
from .nets.ngransac import NGRansacNet, is_official_state
from .pruner import PRUNER_CONF, PrunerMatcher

NGRANSAC_CUT = -1.5
"""Default cut on ``log p + log N`` for NG-RANSAC's networks: the best F-score of ``ngransac-rs-r1.00`` on every 1-NN
match of the hard validation set hard20 (``docs/nets.md``, "NG-RANSAC's released networks")."""


class CNe(PrunerMatcher):
    default_conf = {**PRUNER_CONF, "inlier_threshold": None}
    """``inlier_threshold``: null is the weights' own rule (logit > 0 for CNe, ``NGRANSAC_CUT`` for NG-RANSAC)."""
    weights_name = "cne"

    def resolve_side(self, conf, path):
        """CNe's cues as the base class resolves them; ``[ratio]`` for an NG-RANSAC network."""
        if path is None or not is_official_state(read_checkpoint(path)[0]):
            return super().resolve_side(conf, path)
        if conf["side"] is not None and list(conf["side"]) != ["ratio"]:
            raise ConfigError(f"cne.side: {path} is an NG-RANSAC network, whose only side input is the ratio; "
                              f"set side to [ratio] or leave it null, not {list(conf['side'])}")
        return ("ratio",)

    def build_net(self, conf, side_channels):
        return CNeNet(side_channels=side_channels)

    def load_net(self, path, conf, side_channels):
        state, source = read_checkpoint(path)
        if is_official_state(state):
            return NGRansacNet.load_official(path)
        net = CNeNet(side_channels=side_channels)
        load_strict(net, state, source)
        return net

    def threshold(self) -> float:
        """The cut on the network's logits (for NG-RANSAC, on ``log p + log N``)."""
        if self.conf["inlier_threshold"] is not None:
            return float(self.conf["inlier_threshold"])
        return NGRANSAC_CUT if isinstance(self.net, NGRansacNet) else 0.0

    def decide(self, out):
        logits, cut = out["logits"][-1].float(), self.threshold()
        return logits > cut, torch.sigmoid(logits - cut)

    def score(self, out):
        return out["logits"][-1].float()
