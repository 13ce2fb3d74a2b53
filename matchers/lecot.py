"""LeCoT (Dai, Du, Tang): Transformer pruner, 2000 → 1000 → 500, every candidate checked against its E."""
from __future__ import annotations

import torch

from .base import ConfigError
from .nets import LeCoTNet
from .protocol import GT_INLIER_THRESHOLD
from .pruner import PRUNER_CONF, PrunerMatcher, checked_sides


DECISIONS = ("residual", "logit", "residual_or_logit")
PROSAC_ORDERS = ("decision", "mean")


class LeCoT(PrunerMatcher):
    """LeCoT's inlier decision, ``decision``:

    - ``residual`` (the paper's rule): symmetric epipolar distance to the estimated E below
      ``inlier_threshold`` (official 1e-4, ``GT_INLIER_THRESHOLD``). A wrong E discards every candidate of the pair.
    - ``logit``: the first block's refined logit over all N candidates above ``logit_threshold`` (0 by default),
      independent of E.
    - ``residual_or_logit`` (default): either, so a pair with a wrong E keeps what the network trusts. Chosen on
      the NN-ratio candidates on held-out KITTI-2 (``docs/results.md``, ``--only kitti2-pose`` and ``kitti2-night``).

    The confidence is 0.5 at each rule's threshold (the larger of the two for the union).

    ``prosac_order``, the order the PROSAC post-step samples the kept candidates in (:attr:`Pruned.order`):

    - ``decision`` (default): the confidence above.
    - ``mean``: the mean of the residual rule's and the logit rule's scores, whatever ``decision`` is (each score
      0.5 at its ``inlier_threshold`` or ``logit_threshold``), so a candidate near ê *and* trusted by the network
      comes first. It scores higher in relative pose on hard20 and KITTI-2 but localized fewer night queries within
      (0.25 m, 2°) on the embedded scene and KITTI-2, so it is not the default (``matchers/weights/lecot.md``,
      fourteenth session).
    """

    default_conf = {**PRUNER_CONF, "inlier_threshold": GT_INLIER_THRESHOLD, "decision": "residual_or_logit",
                    "logit_threshold": 0.0, "prosac_order": "decision"}
    weights_name = "lecot"

    def _init(self, conf):
        if conf["decision"] not in DECISIONS:
            raise ConfigError(f"lecot.decision must be one of {', '.join(DECISIONS)}, got {conf['decision']!r}")
        if conf["prosac_order"] not in PROSAC_ORDERS:
            raise ConfigError(f"lecot.prosac_order must be one of {', '.join(PROSAC_ORDERS)}, "
                              f"got {conf['prosac_order']!r}")
        super()._init(conf)

    def build_net(self, conf, side_channels):
        return LeCoTNet(side_channels=side_channels)

    def load_net(self, path, conf, side_channels):
        return checked_sides(LeCoTNet.load_official(path), side_channels, path)

    def _rules(self, out):
        """(kept, score) of the residual rule and of the logit rule, each score 0.5 at its threshold."""
        thr = self.conf["inlier_threshold"]
        residuals = out["residuals"].float()
        logits = out["logits"][1].float()
        cut = float(self.conf["logit_threshold"])
        return (residuals < thr, thr / (thr + residuals)), (logits > cut, torch.sigmoid(logits - cut))

    def decide(self, out):
        (by_residual, residual_score), (by_logit, logit_score) = self._rules(out)
        if self.conf["decision"] == "residual":
            return by_residual, residual_score
        if self.conf["decision"] == "logit":
            return by_logit, logit_score
        return by_residual | by_logit, torch.maximum(residual_score, logit_score)

    def order(self, out, confidence):
        if self.conf["prosac_order"] == "decision":
            return confidence
        (_, residual_score), (_, logit_score) = self._rules(out)
        return (residual_score + logit_score) / 2

    def score(self, out):
        """Minus the epipolar residual to ê: LeCoT's test ranks by the smallest residuals."""
        return -out["residuals"].float()
