# Aachen Day-Night v1.0: SIFT + LeCoT pruning of the NN-ratio (0.8, mutual) matches (--matcher lecot-ratio), the
# default until 2026-12-19 (docs/results.md); sift_lecot.yaml is the default now.
# python -m loc_pipeline.localize --config configs/aachen/sift_lecot_ratio.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: lecot
  weights: bundled          # or an official model_best.pth
  ratio_threshold: 0.8      # the pruner sees what NN-ratio keeps
  do_mutual_check: true
  small_input: nn           # fewer than 32 candidates: kept unpruned
  decision: residual_or_logit  # residual to E below 1e-4 or first-block logit > 0, chosen on KITTI-2 (docs/results.md)
  inlier_threshold: 1.0e-4  # episym to the estimated E
  ransac: null
