# Aachen Day-Night v1.0: SIFT + LeCoT on the wide candidates (every 1-NN match up to ratio 0.95, no mutual check)
# with side information (ratio, mutual flag, scale and orientation changes), --matcher lecot-wide; the weights
# (matchers/weights/lecot_wide.pth) record their side cues; a PROSAC post-step and at least 15 matches a pair, as
# the lecot-wide preset. Measured in docs/results.md ("Headroom", "..., wide candidates").
# python -m loc_pipeline.localize --config configs/aachen/sift_lecot_wide.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: lecot
  weights: bundled          # lecot_wide.pth for these candidates
  ratio_threshold: 0.95     # wide candidates
  do_mutual_check: false
  small_input: nn           # fewer than 32 candidates: kept unpruned
  decision: residual_or_logit
  inlier_threshold: 1.0e-4
  ransac: prosac            # post-step in the order of the decision's confidence
  min_matches: 15           # a pair keeping fewer keeps none (pairs that do not overlap)
