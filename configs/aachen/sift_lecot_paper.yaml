# Aachen Day-Night v1.0 with SIFT and the LeCoT paper's protocol (Table 6): every 1-NN match, the residual rule,
# no post-step: the preset lecot-paper.
# python -m loc_pipeline.localize --config configs/aachen/sift_lecot_paper.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: lecot-paper
  # weights: official      # the authors' YFCC model (downloaded once and verified) instead of lecot_ratio.pth
