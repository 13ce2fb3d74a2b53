# Aachen Day-Night v1.0 with SIFT and LeCoT pruning NN-ratio's matches, no post-step: the preset lecot-ratio.
# python -m loc_pipeline.localize --config configs/aachen/sift_lecot_ratio.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: lecot-ratio
