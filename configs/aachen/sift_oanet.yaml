# Aachen Day-Night v1.0: SIFT + OANet pruning of the NN-ratio (0.8, mutual) matches (as sift_lecot.yaml,
# --matcher oanet).
# python -m loc_pipeline.localize --config configs/aachen/sift_oanet.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: oanet
  weights: bundled
  ratio_threshold: 0.8
  do_mutual_check: true
  small_input: nn
  inlier_threshold: 0.0     # logit > 0
  ransac: null
