# Aachen Day-Night v1.0: SIFT + OANet on the wide candidates with side information (oanet_wide.pth), then PROSAC,
# as sift_lecot.yaml (--matcher oanet); --matcher oanet-ratio prunes the NN-ratio matches instead.
# python -m loc_pipeline.localize --config configs/aachen/sift_oanet.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: oanet
  weights: bundled
  ratio_threshold: 0.95
  do_mutual_check: false
  small_input: nn
  inlier_threshold: 0.0     # logit > 0
  ransac: prosac
  min_matches: 0
