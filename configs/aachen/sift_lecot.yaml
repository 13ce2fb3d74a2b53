# Aachen Day-Night v1.0 with SIFT and LeCoT at its recommended configuration, the preset lecot (matchers/presets.py):
# every 1-NN match up to ratio 0.95 with side information, pruned by lecot.pth, then PROSAC.
# python -m loc_pipeline.localize --config configs/aachen/sift_lecot.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: lecot               # any key of the preset may follow, e.g. logit_threshold: 1.0
