# Aachen Day-Night v1.0 with SIFT and CNe at its recommended configuration, the preset cne (as sift_lecot.yaml).
# python -m loc_pipeline.localize --config configs/aachen/sift_cne.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: cne
