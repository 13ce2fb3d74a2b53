"""Essential matrices from calibrated correspondences by a named robust estimator: the relative-pose evaluator's
pose and the pruners' optional post-step.

``ransac``: OpenCV's RANSAC (``cv2.RANSAC``, the OANet protocol). ``prosac``: OpenCV USAC with the PROSAC sampler,
which draws its first samples among the best-ranked correspondences and widens the pool as it goes, so a good
ranking (a pruner's confidence, Lowe's ratio) finds the model in fewer samples; the points go to OpenCV sorted by
the caller's ``confidence`` and the mask comes back in the caller's order (OpenCV's PROSAC also stops early once
the best-ranked min(N/2, 100) or more points hold enough inliers for its confidence, so a ranking that puts a
wrong but consistent group first can end it on that group). ``magsac``: OpenCV USAC's MAGSAC++
(scored over a range of noise scales up to ten times the threshold, sigma-consensus local optimization).
``pycolmap``: pycolmap's LO-RANSAC. Every OpenCV method gets the identity camera, ``prob`` 0.999 and at most 1,000
iterations (findEssentialMat's default; UsacParams' is 5,000); the threshold is in calibrated units for all:
OpenCV compares it with the Sampson distance (USAC divides it by the mean focal length, 1 here), pycolmap's
``max_error`` is divided by the focal length of its unit camera. Every method is deterministic: USAC seeds its own
generator (state 0) on every call, and OpenCV 5.1's ``cv2.RANSAC`` for essential matrices gives the same result
whatever ``cv2.setRNGSeed`` was given.

OpenCV 5.1's ``cv2.RANSAC`` aborts the whole estimate when one minimal sample is degenerate (a ``solvePoly``
assertion), which the wide candidates, with no mutual check, make common: two candidates sharing a keypoint. Being
deterministic, a plain retry aborts again, so a retry of ``ransac`` runs the same plain RANSAC (uniform sampling,
inlier-count score, no local optimization or polishing) in USAC's framework, which did not abort on these pairs,
with generator state 1, 2, …; the first attempt stays ``cv2.RANSAC``, so a pair that did not abort is unchanged.

Being deterministic, one estimate per pair is one draw of a random process: a pair near the edge of success
succeeds or fails by its sample sequence, and any change of its input (another set of kept matches) draws anew.
``draw`` k ≥ 1 of ``ransac`` is the same plain RANSAC in USAC with generator states of their own (k·``RETRIES`` + the
attempt), so the relative-pose evaluator can average a pair over several draws; draw 0 is the estimate above.
``draw`` k ≥ 1 of ``prosac`` is ``cv2.USAC_PROSAC`` spelled out as ``UsacParams`` (PROSAC sampler, MSAC score,
inner local optimization of 20 iterations on samples of 12, no polisher: with generator state 0 these give
``cv2.USAC_PROSAC``'s E and mask bit for bit, checked on 358 candidate sets of hard20 and KITTI-2) with the
generator states of ``ransac``'s draws.
"""
from __future__ import annotations

import cv2
import numpy as np

from .base import ConfigError
from .protocol import RANSAC_THRESHOLD

METHODS = ("ransac", "prosac", "magsac", "pycolmap")
OPENCV_FLAGS = {"ransac": cv2.RANSAC, "prosac": cv2.USAC_PROSAC, "magsac": cv2.USAC_MAGSAC}
ALIASES = {"opencv": "ransac"}
"""Other names of a method: the pruners' ``ransac: opencv`` is OpenCV's RANSAC."""
MAX_ITERS = 1000
PROB = 0.999
RETRIES = 5
"""Attempts of an OpenCV estimate that raises before it counts as no fit (module docstring)."""
DRAW_METHODS = ("ransac", "prosac")
"""The methods with draws (``fit_essential``'s ``draw``)."""


def check_method(method: str, key: str = "estimator") -> str:
    """The canonical name of estimator ``method``; a ConfigError naming ``key`` and the choices otherwise."""
    name = ALIASES.get(method, method)
    if name not in METHODS:
        raise ConfigError(f"{key} must be one of {', '.join(METHODS)}, got {method!r}")
    return name


def fit_essential(x0: np.ndarray, x1: np.ndarray, method: str = "ransac", threshold: float = RANSAC_THRESHOLD,
                  confidence: np.ndarray | None = None, prob: float = PROB, retries: int = RETRIES, draw: int = 0):
    """(E, inlier mask (N,) bool) of an essential matrix fitted to calibrated points (N, 2) by ``method``, or
    (None, all False) when it cannot fit. E is OpenCV's stack of 3×3 solutions (several for ``ransac``) or
    pycolmap's one. ``confidence`` (N,), larger = better, orders the points for ``prosac`` (given order without
    it). An OpenCV call that raises (OpenCV 5.1 on a degenerate minimal sample) is tried up to ``retries`` times;
    ``ransac``'s retries are USAC's plain RANSAC with a new generator state each, and so is every attempt of its
    ``draw`` k ≥ 1; ``prosac``'s draw k ≥ 1 is its own parameters with such states (module docstring)."""
    method = check_method(method)
    if draw and method not in DRAW_METHODS:
        raise ValueError(f"draw {draw}: only {', '.join(DRAW_METHODS)} have draws, not {method!r}")
    none = (None, np.zeros(len(x0), bool))
    if len(x0) < 5:
        return none
    if method == "pycolmap":
        return _pycolmap(x0, x1, threshold) or none
    order = None
    if method == "prosac" and confidence is not None:
        order = np.argsort(-np.asarray(confidence, np.float64).reshape(-1), kind="stable")
        x0, x1 = x0[order], x1[order]
    E = mask = None
    for attempt in range(max(1, retries)):
        try:
            state = draw * max(1, retries) + attempt
            if (method == "ransac" and (attempt or draw)) or (method == "prosac" and draw):
                K, dist = np.eye(3), np.zeros((1, 5))
                params = (uniform_ransac_params if method == "ransac" else prosac_params)(threshold, prob, state)
                E, mask = cv2.findEssentialMat(x0, x1, K, K, dist, dist, params=params)
            else:
                E, mask = cv2.findEssentialMat(x0, x1, np.eye(3), method=OPENCV_FLAGS[method], prob=prob,
                                               threshold=threshold, maxIters=MAX_ITERS)
            break
        except cv2.error:
            E = mask = None
    if E is None or mask is None or E.size == 0 or E.shape[0] % 3:
        return none
    keep = mask.ravel().astype(bool)
    if order is not None:
        keep = keep[np.argsort(order)]
    return E, keep


def uniform_ransac_params(threshold: float, prob: float, state: int) -> "cv2.UsacParams":
    """USAC's parameters for plain RANSAC (uniform samples, inlier count, no local optimization or polishing, at most
    ``MAX_ITERS`` iterations) with generator state ``state``: ``ransac``'s retry after an abort."""
    params = cv2.UsacParams()
    params.threshold, params.confidence, params.maxIterations = threshold, prob, MAX_ITERS
    params.sampler, params.score, params.loMethod = cv2.SAMPLING_UNIFORM, cv2.SCORE_METHOD_RANSAC, cv2.LOCAL_OPTIM_NULL
    params.final_polisher = cv2.NONE_POLISHER
    params.randomGeneratorState = int(state)
    return params


def prosac_params(threshold: float, prob: float, state: int) -> "cv2.UsacParams":
    """USAC's parameters of ``cv2.USAC_PROSAC`` (module docstring) with generator state ``state``: ``prosac``'s
    draws."""
    params = cv2.UsacParams()
    params.threshold, params.confidence, params.maxIterations = threshold, prob, MAX_ITERS
    params.sampler, params.score, params.loMethod = cv2.SAMPLING_PROSAC, cv2.SCORE_METHOD_MSAC, cv2.LOCAL_OPTIM_INNER_LO
    params.loIterations, params.loSampleSize = 20, 12
    params.final_polisher = cv2.NONE_POLISHER
    params.randomGeneratorState = int(state)
    return params


def _pycolmap(x0: np.ndarray, x1: np.ndarray, threshold: float):
    import pycolmap
    cam = pycolmap.Camera(model="PINHOLE", width=2, height=2, params=[1.0, 1.0, 0.0, 0.0])
    opts = pycolmap.RANSACOptions()
    opts.max_error = threshold
    ret = pycolmap.estimate_essential_matrix(x0.astype(np.float64), x1.astype(np.float64), cam, cam, opts)
    return None if ret is None else (np.asarray(ret["E"], np.float64), np.asarray(ret["inlier_mask"], bool))


def ransac_filter(x0: np.ndarray, x1: np.ndarray, method: str, threshold: float,
                  confidence: np.ndarray | None = None) -> np.ndarray:
    """Inlier mask of an essential matrix fitted to calibrated points by ``method`` (:func:`fit_essential`;
    ``opencv`` is ``ransac``); all False when it cannot fit."""
    return fit_essential(x0, x1, method, threshold, confidence)[1]
