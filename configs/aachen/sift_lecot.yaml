# Aachen Day-Night v1.0: SIFT + LeCoT, the pruner's default (--matcher lecot): every 1-NN match up to ratio 0.95,
# no mutual check (the wide candidates), with side information (ratio, mutual flag, scale and orientation
# changes, recorded in matchers/weights/lecot_wide.pth), then a PROSAC post-step.
# Measured in docs/results.md ("The headroom above NN-ratio", "..., wide candidates").
# sift_lecot_ratio.yaml prunes the NN-ratio matches instead (the default until 2026-12-19); sift_lecot_paper.yaml
# is the LeCoT paper's protocol (Table 6, every 1-NN match).
# python -m loc_pipeline.localize --config configs/aachen/sift_lecot.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: lecot
  weights: bundled          # lecot_wide.pth for these candidates, or an official model_best.pth
  ratio_threshold: 0.95     # wide candidates
  do_mutual_check: false
  small_input: nn           # fewer than 32 candidates: kept unpruned
  decision: residual_or_logit  # residual to E below 1e-4 or first-block logit > 0
  inlier_threshold: 1.0e-4  # episym to the estimated E
  ransac: prosac            # post-step, sampling in the order below
  prosac_order: fitted      # the score fitted on training dumps that lecot_wide.pth records (matchers/weights/lecot.md)
  min_matches: 0            # no floor (15, COLMAP's two-view floor, left queries without a pose)
