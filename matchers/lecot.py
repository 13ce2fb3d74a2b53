"""LeCoT (Dai, Du, Tang): Transformer pruner, 2000 → 1000 → 500, every candidate checked against its E."""
from __future__ import annotations

import math

import torch

from .base import ConfigError
from .nets import LeCoTNet
from .nets._checkpoint import read_meta
from .protocol import GT_INLIER_THRESHOLD
from .pruner import PRUNER_CONF, PrunerMatcher, checked_sides
from .side import candidate_quantities


DECISIONS = ("residual", "logit", "residual_or_logit")
PROSAC_ORDERS = ("decision", "mean", "fitted")
ORDER_FEATURES = ("log_residual", "logit", "ratio", "mutual")
"""The inputs of the ``fitted`` order, each (B, N): log(inlier_threshold / residual), the first block's logit minus
``logit_threshold``, the candidate's ratio and mutual flag (:func:`order_features`)."""


class LeCoT(PrunerMatcher):
    """LeCoT's inlier decision, ``decision``:

    - ``residual`` (the paper's rule, ``lecot-paper``): symmetric epipolar distance to the estimated E below
      ``inlier_threshold`` (official 1e-4, ``GT_INLIER_THRESHOLD``). A wrong E discards every candidate of the pair.
    - ``logit``: the first block's refined logit over all N candidates above ``logit_threshold`` (0 by default),
      independent of E.
    - ``residual_or_logit`` (default): either, so a pair with a wrong E keeps what the network trusts.

    The confidence is 0.5 at each rule's threshold (the larger of the two for the union).

    ``prosac_order``, the order the PROSAC post-step samples the kept candidates in (:attr:`Pruned.order`):

    - ``fitted`` (default): the linear score of :data:`ORDER_FEATURES` with the weights the weights file's
      ``meta.order_weights`` records (``python -m matchers.training.fit_order``, a logistic regression on training
      dumps; ``lecot.pth`` has them). A file without them, and random weights, are refused by name.
    - ``decision``: the confidence above (the ``lecot-ratio`` and ``lecot-paper`` presets, whose files record no
      fitted order).
    - ``mean``: the mean of the residual rule's and the logit rule's scores, whatever ``decision`` is (each score
      0.5 at its ``inlier_threshold`` or ``logit_threshold``).
    """

    default_conf = {**PRUNER_CONF, "inlier_threshold": GT_INLIER_THRESHOLD, "decision": "residual_or_logit",
                    "logit_threshold": 0.0, "prosac_order": "fitted"}
    weights_name = "lecot"

    def _init(self, conf):
        if conf["decision"] not in DECISIONS:
            raise ConfigError(f"lecot.decision must be one of {', '.join(DECISIONS)}, got {conf['decision']!r}")
        if conf["prosac_order"] not in PROSAC_ORDERS:
            raise ConfigError(f"lecot.prosac_order must be one of {', '.join(PROSAC_ORDERS)}, "
                              f"got {conf['prosac_order']!r}")
        super()._init(conf)
        self.order_weights = None
        if conf["prosac_order"] == "fitted":
            self.order_weights = fitted_order_weights(getattr(self, "weights_path", None))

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

    def order(self, out, confidence, quantities=None):
        if self.conf["prosac_order"] == "decision":
            return confidence
        if self.conf["prosac_order"] == "fitted":
            features = order_features(out, quantities or {}, self.conf["inlier_threshold"],
                                      float(self.conf["logit_threshold"]))
            return sum(self.order_weights[k] * features[k] for k in ORDER_FEATURES)
        (_, residual_score), (_, logit_score) = self._rules(out)
        return (residual_score + logit_score) / 2

    def quantities(self, data, cands):
        """The side cues' quantities, and with the ``fitted`` order the ratio and mutual flag it ranks by even for a
        network without side channels."""
        quantities = super().quantities(data, cands)
        if self.conf["prosac_order"] == "fitted":
            quantities = {**candidate_quantities(cands.ratio0, cands.mutual), **quantities}
        return quantities

    def score(self, out):
        """Minus the epipolar residual to ê: LeCoT's test ranks by the smallest residuals."""
        return -out["residuals"].float()


def order_features(out: dict, quantities: dict, inlier_threshold: float, logit_threshold: float = 0.0) -> dict:
    """The :data:`ORDER_FEATURES` (B, N) of LeCoT's outputs ``out`` and the candidates' side ``quantities`` (their
    ``ratio`` and ``mutual``, :func:`matchers.side.candidate_quantities`). The log residual is clipped to ±20."""
    missing = [k for k in ("ratio", "mutual") if k not in quantities]
    if missing:
        raise ValueError(f"LeCoT's fitted order needs the candidates' {' and '.join(missing)}")
    residuals = out["residuals"].float()
    logits = out["logits"][1].float()
    log_residual = (math.log(inlier_threshold) - torch.log(residuals.clamp(min=1e-30))).clamp(-20.0, 20.0)
    side = {k: torch.as_tensor(quantities[k]).float().to(logits.device).expand_as(logits) for k in ("ratio", "mutual")}
    return {"log_residual": log_residual, "logit": logits - logit_threshold, **side}


def fitted_order_weights(path) -> dict[str, float]:
    """The ``fitted`` order's weights from weights file ``path``'s ``meta.order_weights``; a clear error without."""
    if path is None:
        raise ConfigError("lecot.prosac_order 'fitted' reads its weights from the weights file, and the weights are "
                          "random: choose prosac_order 'decision' or 'mean'")
    recorded = read_meta(path).get("order_weights")
    if not isinstance(recorded, dict) or sorted(recorded) != sorted(ORDER_FEATURES):
        raise ConfigError(f"lecot.prosac_order 'fitted' needs meta.order_weights ({', '.join(ORDER_FEATURES)}) in "
                          f"the weights file, and {path} has none: make one with python -m "
                          "matchers.training.fit_order, or choose prosac_order 'decision' or 'mean'")
    return {k: float(recorded[k]) for k in ORDER_FEATURES}
