# Aachen Day-Night v1.0 with SIFT and hloc's NN-mutual (mutual nearest neighbours, no ratio test): the preset NN-mutual.
# python -m loc_pipeline.localize --config configs/aachen/sift_nn-mutual.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: NN-mutual
