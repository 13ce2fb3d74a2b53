"""The constants of the matching and evaluation protocol, in one place.

Every module that applies one of these rules imports it from here, so a changed protocol is one edit.
"""

RATIO_THRESHOLD = 0.8
"""Lowe's ratio d1 / d2 that hloc's NN-ratio matcher and the ``*-ratio`` presets' candidates keep (<=)."""

WIDE_RATIO_THRESHOLD = 0.95
"""The loose ratio of the wide candidates: every 1-NN match up to it (no mutual check) goes to the network, which
can keep a distinctive-enough match that the 0.8 test rejects."""

GT_INLIER_THRESHOLD = 1e-4
"""A correspondence is a ground-truth inlier when its symmetric epipolar distance to the true essential matrix,
in normalized coordinates, is below this (CNe/OANet/LeCoT's ``obj_geod_th``); LeCoT's residual rule uses the same
threshold on its own essential matrix."""

RANSAC_THRESHOLD = 1e-3
"""Inlier threshold, in normalized coordinates, of the essential-matrix RANSAC that the evaluator and the
pruners' optional RANSAC post-step run (OANet's test protocol)."""
