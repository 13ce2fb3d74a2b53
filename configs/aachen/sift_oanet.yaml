# Aachen Day-Night v1.0 with SIFT and OANet at its recommended configuration, the preset oanet (as sift_lecot.yaml).
# python -m loc_pipeline.localize --config configs/aachen/sift_oanet.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: oanet
