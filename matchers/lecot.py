"""LeCoT (Dai, Du, Tang): Transformer pruner, 2000 → 1000 → 500, every candidate checked against its E."""
from __future__ import annotations

import torch

from .base import ConfigError
from .nets import LeCoTNet
from .protocol import GT_INLIER_THRESHOLD
from .pruner import PRUNER_CONF, PrunerMatcher, checked_sides


DECISIONS = ("residual", "logit", "residual_or_logit")


class LeCoT(PrunerMatcher):
    """LeCoT's inlier decision, ``decision``:

    - ``residual`` (the paper's rule): symmetric epipolar distance to the estimated E below
      ``inlier_threshold`` (official 1e-4, ``GT_INLIER_THRESHOLD``). A wrong E discards every candidate of the pair.
    - ``logit``: the first block's refined logit over all N candidates above ``logit_threshold`` (0 by default),
      independent of E.
    - ``residual_or_logit`` (default): either, so a pair with a wrong E keeps what the network trusts. Chosen on
      the NN-ratio candidates on held-out KITTI-2 (``docs/results.md``, ``--only kitti2-pose`` and ``kitti2-night``).

    The confidence is 0.5 at each rule's threshold (the larger of the two for the union).
    """

    default_conf = {**PRUNER_CONF, "inlier_threshold": GT_INLIER_THRESHOLD, "decision": "residual_or_logit",
                    "logit_threshold": 0.0}
    weights_name = "lecot"

    def _init(self, conf):
        if conf["decision"] not in DECISIONS:
            raise ConfigError(f"lecot.decision must be one of {', '.join(DECISIONS)}, got {conf['decision']!r}")
        super()._init(conf)

    def build_net(self, conf, side_channels):
        return LeCoTNet(side_channels=side_channels)

    def load_net(self, path, conf, side_channels):
        return checked_sides(LeCoTNet.load_official(path), side_channels, path)

    def decide(self, out):
        thr = self.conf["inlier_threshold"]
        residuals = out["residuals"].float()
        by_residual, residual_score = residuals < thr, thr / (thr + residuals)
        if self.conf["decision"] == "residual":
            return by_residual, residual_score
        logits = out["logits"][1].float()
        cut = float(self.conf["logit_threshold"])
        by_logit, logit_score = logits > cut, torch.sigmoid(logits - cut)
        if self.conf["decision"] == "logit":
            return by_logit, logit_score
        return by_residual | by_logit, torch.maximum(residual_score, logit_score)

    def score(self, out):
        """Minus the epipolar residual to ê: LeCoT's test ranks by the smallest residuals."""
        return -out["residuals"].float()
