# Aachen Day-Night v1.0: SIFT + LeCoT pruning of plain 1-NN candidates (the LeCoT paper's protocol, Table 6,
# --matcher lecot-paper).
# python -m loc_pipeline.localize --config configs/aachen/sift_lecot_paper.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: lecot
  weights: bundled          # or an official model_best.pth
  ratio_threshold: null     # plain 1-NN candidates, as in the paper
  do_mutual_check: false
  small_input: none
  decision: residual        # the paper's rule; or logit, residual_or_logit
  inlier_threshold: 1.0e-4  # episym to the estimated E
  ransac: null
