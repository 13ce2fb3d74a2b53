# Aachen Day-Night v1.0: SIFT + CNe pruning of the NN-ratio (0.8, mutual) matches (as sift_lecot.yaml,
# --matcher cne).
# python -m loc_pipeline.localize --config configs/aachen/sift_cne.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: cne
  weights: bundled
  ratio_threshold: 0.8
  do_mutual_check: true
  small_input: nn
  inlier_threshold: null  # the weights' own rule: logit > 0 for CNe's weights
  ransac: null
