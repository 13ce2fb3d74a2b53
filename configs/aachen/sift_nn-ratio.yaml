# Aachen Day-Night v1.0 with SIFT and hloc's NN-ratio (ratio 0.8, mutual check): the preset NN-ratio.
# python -m loc_pipeline.localize --config configs/aachen/sift_nn-ratio.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: NN-ratio
