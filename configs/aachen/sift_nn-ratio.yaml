# Aachen Day-Night v1.0: SIFT + nearest neighbour with Lowe's ratio 0.8 and mutual check (hloc's NN-ratio,
# --matcher NN-ratio).
# python -m loc_pipeline.localize --config configs/aachen/sift_nn-ratio.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: nearest_neighbor
  ratio_threshold: 0.8
  do_mutual_check: true
