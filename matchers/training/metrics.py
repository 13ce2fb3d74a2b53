"""OANet/CNe evaluation protocol (spec §6): pose errors, RANSAC (or another estimator of
:mod:`matchers.estimators`) and non-RANSAC decomposition, mAP, P/R/F.

Every OpenCV call is guarded: a failure counts as a failed pair (err_q = π, err_t = π/2), because OpenCV 5's
``findEssentialMat`` raises on degenerate samples where OpenCV 4 returned None.
"""
from __future__ import annotations

import cv2
import numpy as np

from matchers.estimators import fit_essential
from matchers.protocol import GT_INLIER_THRESHOLD, RANSAC_THRESHOLD

FAIL = (np.pi, np.pi / 2)
THS = np.arange(7) * 5


def quaternion_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (eigenvector method, as in transformations.py)."""
    M = np.asarray(R, dtype=np.float64)[:3, :3]
    m00, m01, m02 = M[0]
    m10, m11, m12 = M[1]
    m20, m21, m22 = M[2]
    K = np.array([
        [m00 - m11 - m22, 0.0, 0.0, 0.0],
        [m01 + m10, m11 - m00 - m22, 0.0, 0.0],
        [m02 + m20, m12 + m21, m22 - m00 - m11, 0.0],
        [m21 - m12, m02 - m20, m10 - m01, m00 + m11 + m22],
    ]) / 3.0
    w, V = np.linalg.eigh(K)
    q = V[[3, 0, 1, 2], np.argmax(w)]
    if q[0] < 0.0:
        q = -q
    return q


def evaluate_R_t(R_gt, t_gt, R, t, eps: float = 1e-15) -> tuple[float, float]:
    """err_q = arccos(1 - 2 max(eps, 1 - (q̂·q)²)), err_t = arccos(sqrt(1 - max(eps, 1 - (t̂·t)²))), radians."""
    t = np.asarray(t, np.float64).flatten()
    t_gt = np.asarray(t_gt, np.float64).flatten()
    q_gt = quaternion_from_matrix(R_gt)
    q = quaternion_from_matrix(R)
    q = q / (np.linalg.norm(q) + eps)
    q_gt = q_gt / (np.linalg.norm(q_gt) + eps)
    loss_q = np.maximum(eps, 1.0 - np.sum(q * q_gt) ** 2)
    err_q = float(np.arccos(np.clip(1 - 2 * loss_q, -1.0, 1.0)))
    t = t / (np.linalg.norm(t) + eps)
    t_gt = t_gt / (np.linalg.norm(t_gt) + eps)
    loss_t = np.maximum(eps, 1.0 - np.sum(t * t_gt) ** 2)
    err_t = float(np.arccos(np.clip(np.sqrt(1 - loss_t), -1.0, 1.0)))
    if not (np.isfinite(err_q) and np.isfinite(err_t)):
        return FAIL
    return err_q, err_t


def _recover_pose(E, p1, p2, mask=None):
    try:
        if mask is None:
            n, R, t, m = cv2.recoverPose(np.ascontiguousarray(E, np.float64), p1, p2)
        else:
            n, R, t, m = cv2.recoverPose(np.ascontiguousarray(E, np.float64), p1, p2, mask=mask.copy())
        return int(n), R, t
    except cv2.error:
        return 0, None, None


def find_essential(p1: np.ndarray, p2: np.ndarray, threshold: float = RANSAC_THRESHOLD, prob: float = 0.999,
                   retries: int = 5, method: str = "ransac", confidence: np.ndarray | None = None, draw: int = 0):
    """E by ``method`` (:func:`matchers.estimators.fit_essential`: K = I; ``confidence`` orders the points for
    ``prosac``) on normalized points; (E stack, uint8 mask (N, 1)) or (None, None).

    OpenCV 5 aborts the whole RANSAC when one minimal sample is degenerate (solvePoly assertion); the call is
    retried, with the RNG advanced, up to ``retries`` times before the pair counts as a failure.
    """
    E, keep = fit_essential(p1, p2, method, threshold, confidence, prob, retries, draw)
    if E is None:
        return None, None
    return E, keep.astype(np.uint8).reshape(-1, 1)


def eval_decompose(p1s, p2s, dR, dt, mask=None, threshold: float = RANSAC_THRESHOLD, prob: float = 0.999,
                   method: str = "ransac", confidence: np.ndarray | None = None, draw: int = 0):
    """E by ``method`` (its ``draw``, :func:`matchers.estimators.fit_essential`) on the masked points
    (``confidence``, over all points, orders them for ``prosac``), recoverPose per 3×3 candidate keeping most
    inliers → (err_q, err_t)."""
    p1s = np.ascontiguousarray(p1s, np.float64)
    p2s = np.ascontiguousarray(p2s, np.float64)
    if mask is not None:
        p1s, p2s = p1s[mask], p2s[mask]
        confidence = None if confidence is None else np.asarray(confidence).reshape(-1)[mask]
    if len(p1s) < 5:
        return FAIL
    E, inl = find_essential(p1s, p2s, threshold, prob, method=method, confidence=confidence, draw=draw)
    if E is None:
        return FAIL
    best, R, t = 0, None, None
    for Ei in np.split(E, len(E) // 3):
        n, Ri, ti = _recover_pose(Ei, p1s, p2s, inl)
        if n > best:
            best, R, t = n, Ri, ti
    if R is None:
        return FAIL
    return evaluate_R_t(dR, dt, R, t)


def eval_nondecompose(p1s, p2s, E_hat, dR, dt, scores, ascending: bool = False):
    """recoverPose(ê) on the top 10 % by score (largest logits; smallest residuals when ``ascending``)."""
    scores = np.asarray(scores, np.float64).reshape(-1)
    num_top = max(1, len(scores) // 10)
    if ascending:
        mask = scores <= np.sort(scores)[min(num_top, len(scores) - 1)]
    else:
        mask = scores >= np.sort(scores)[::-1][min(num_top, len(scores) - 1)]
    p1 = np.ascontiguousarray(p1s[mask], np.float64)
    p2 = np.ascontiguousarray(p2s[mask], np.float64)
    E_hat = np.asarray(E_hat, np.float64).reshape(3, 3)
    if len(p1) < 5 or not np.all(np.isfinite(E_hat)):
        return FAIL
    n, R, t = _recover_pose(E_hat, p1, p2)
    if R is None:
        return FAIL
    return evaluate_R_t(dR, dt, R, t)


def pose_map(err_q, err_t) -> dict:
    """mAP at 5..30° from per-pair errors (radians): cumulated histogram of max(err_q, err_t) over THS."""
    err_q = np.asarray(err_q, np.float64)
    err_t = np.asarray(err_t, np.float64)
    if len(err_q) == 0:
        return {f"mAP{int(th)}": 0.0 for th in THS[1:]}
    hist, _ = np.histogram(np.maximum(err_q, err_t) * 180.0 / np.pi, THS)
    acc = np.cumsum(hist.astype(np.float64) / len(err_q))
    return {f"mAP{int(THS[i])}": float(np.mean(acc[:i])) for i in range(1, len(THS))}


def precision_recall(pred: np.ndarray, ys: np.ndarray, th: float | None = GT_INLIER_THRESHOLD) -> tuple[float, float]:
    """Precision (the share of the predicted inliers that are GT inliers) and recall (the share of the GT inliers
    predicted) of a predicted inlier mask for one pair, in [0, 1]. The GT inliers are ``ys < th``, ``ys`` the pair's
    GT residuals, or with ``th=None`` ``ys`` itself, a GT-inlier mask."""
    pred = np.asarray(pred, bool).reshape(-1)
    gt = np.asarray(ys, bool).reshape(-1) if th is None else np.asarray(ys).reshape(-1) < th
    tp = float(np.sum(pred & gt))
    prec = tp / max(float(pred.sum()), 1.0)
    rec = tp / max(float(gt.sum()), 1.0)
    return prec, rec


def summarize(rows: list[dict]) -> dict:
    """Average per-pair P/R over pairs, F from the means, mAP5/mAP20 with and without RANSAC, and with RANSAC per
    draw (``mAP5_ransac_draws``, draw 0 first) where the rows hold ``ransac_draws``."""
    out = {}
    if rows and "prec" in rows[0]:
        p = float(np.mean([r["prec"] for r in rows]))
        r = float(np.mean([r["rec"] for r in rows]))
        out.update(precision=p, recall=r, fscore=2 * p * r / max(p + r, 1e-12))
    for kind in ("ransac", "noransac"):
        if rows and f"err_q_{kind}" in rows[0]:
            m = pose_map([x[f"err_q_{kind}"] for x in rows], [x[f"err_t_{kind}"] for x in rows])
            out[f"mAP5_{kind}"] = m["mAP5"]
            out[f"mAP20_{kind}"] = m["mAP20"]
    if rows and "ransac_draws" in rows[0]:
        per_draw = [pose_map([x["err_q_ransac"] for x in rows], [x["err_t_ransac"] for x in rows])]
        per_draw += [pose_map([x["ransac_draws"][k][0] for x in rows], [x["ransac_draws"][k][1] for x in rows])
                     for k in range(len(rows[0]["ransac_draws"]))]
        out["mAP5_ransac_draws"] = [m["mAP5"] for m in per_draw]
        out["mAP20_ransac_draws"] = [m["mAP20"] for m in per_draw]
    return out
