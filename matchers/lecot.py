"""LeCoT (Dai, Du, Tang): Transformer pruner, 2000 → 1000 → 500, every candidate checked against its E."""
from __future__ import annotations

from .nets import LeCoTNet
from .pruner import PRUNER_CONF, PrunerMatcher


class LeCoT(PrunerMatcher):
    """Inlier ⇔ symmetric epipolar distance to the estimated E below ``inlier_threshold`` (official 1e-4)."""

    default_conf = {**PRUNER_CONF, "inlier_threshold": 1e-4}
    weights_name = "lecot"

    def build_net(self, conf):
        return LeCoTNet()

    def load_net(self, path, conf):
        return LeCoTNet.load_official(path)

    def decide(self, out):
        thr = self.conf["inlier_threshold"]
        residuals = out["residuals"].float()
        return residuals < thr, thr / (thr + residuals)
