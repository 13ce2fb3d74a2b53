# Aachen Day-Night v1.0: SIFT + CNe on the wide candidates with side information (cne_wide.pth), then PROSAC, as
# sift_lecot.yaml (--matcher cne); --matcher cne-ratio prunes the NN-ratio matches instead.
# python -m loc_pipeline.localize --config configs/aachen/sift_cne.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: cne
  weights: bundled
  ratio_threshold: 0.95
  do_mutual_check: false
  small_input: nn
  inlier_threshold: null  # the weights' own rule: logit > 0 for CNe's weights
  ransac: prosac
  min_matches: 0
