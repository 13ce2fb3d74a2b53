"""Comparisons of pruner outputs computed along different kernel paths (batch size, threads, dtype, CPU).

Continuous outputs are compared with a tolerance. A thresholded decision (``matches0``) may differ only
where its score lies within ``margin`` of the decision boundary: every pruner's confidence is 0.5 exactly at
its threshold (LeCoT thr / (thr + residual), OANet and CNe sigmoid(logit) at the default logit threshold 0),
so a flip whose kept side scores 0.5 ± margin is a rounding flip, and anything else is a real difference.
Flips must also be rare.
"""
from __future__ import annotations

import numpy as np

BOUNDARY = 0.5

# Score tolerance per pruner between a batch and one pair at a time, fp32. Batched convolutions round their
# outputs differently (1 ulp); OANet and LeCoT then fit E by an eigen-solve, which amplifies that, and the
# residuals to E feed the decision: scores differed by up to 1.7e-2 (OANet), 6e-3 (LeCoT), 1e-6 (CNe) on an Intel
# Xeon with 2 threads (random and bundled weights, AVX-512 and ATen's default kernels).
# A decision may flip only where its score is within this tolerance of 0.5; test_nets.test_batched_equals_single
# checks in float64 that the batched path computes the same thing.
SCORE_TOL = {"lecot": 1e-2, "oanet": 4e-2, "cne": 1e-4}


def decision_flips(matches_a, scores_a, matches_b, scores_b, margin: float = 0.02) -> dict:
    """Where two runs' ``matches0`` differ, and whether every difference is a near-threshold flip."""
    ma, mb = np.asarray(matches_a).ravel(), np.asarray(matches_b).ravel()
    sa, sb = np.asarray(scores_a, np.float64).ravel(), np.asarray(scores_b, np.float64).ravel()
    differ = ma != mb
    one_sided = (ma[differ] == -1) | (mb[differ] == -1)
    kept_score = np.where(ma[differ] > -1, sa[differ], sb[differ])
    near = np.abs(kept_score - BOUNDARY) <= margin
    return {"count": int(differ.sum()), "total": int(ma.size), "all_one_sided": bool(one_sided.all()),
            "all_near_threshold": bool(near.all()), "kept_scores": kept_score, "differ": differ}


def assert_decisions_agree(matches_a, scores_a, matches_b, scores_b, *, margin: float = 0.02,
                           max_flip_fraction: float = 0.02, score_atol: float = 5e-3, label: str = "") -> int:
    """Assert two runs agree up to rare near-threshold flips and score rounding; returns the flip count."""
    f = decision_flips(matches_a, scores_a, matches_b, scores_b, margin)
    where = f" ({label})" if label else ""
    assert f["all_one_sided"], f"a keypoint got two different partners{where}"
    assert f["all_near_threshold"], (
        f"decisions differ away from the threshold{where}: kept scores {f['kept_scores'].round(4).tolist()}, "
        f"allowed {BOUNDARY} ± {margin}")
    assert f["count"] <= max(2, int(max_flip_fraction * f["total"])), (
        f"{f['count']} of {f['total']} decisions flipped{where}; rounding should flip only a few")
    same = ~f["differ"]
    sa = np.asarray(scores_a, np.float64).ravel()[same]
    sb = np.asarray(scores_b, np.float64).ravel()[same]
    np.testing.assert_allclose(sa, sb, atol=score_atol, rtol=0, err_msg=f"matching scores{where}")
    return f["count"]
