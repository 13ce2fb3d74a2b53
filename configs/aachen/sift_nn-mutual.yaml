# Aachen Day-Night v1.0: SIFT + mutual nearest neighbour, no ratio test (hloc's NN-mutual, --matcher NN-mutual).
# python -m loc_pipeline.localize --config configs/aachen/sift_nn-mutual.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: nearest_neighbor
  ratio_threshold: null
  do_mutual_check: true
