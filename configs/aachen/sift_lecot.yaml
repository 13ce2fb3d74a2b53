# Aachen Day-Night v1.0: SIFT + LeCoT pruning of the NN-ratio (0.8, mutual) matches, the localization default
# (docs/results.md); configs/aachen/sift_lecot_paper.yaml is the LeCoT paper's protocol (Table 6, every 1-NN match).
# python -m loc_pipeline.localize --config configs/aachen/sift_lecot.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
dataset: aachen
extract:
  max_keypoints: 4096
  resize_max: 1600
  rootsift: true
  descriptor_dtype: float16   # 5 GB instead of 10 GB for 5,250 images; keypoints stay float32
pairs:
  db:
    method: covisibility      # top-20 covisible database images in the reference model
    num_matched: 20
  loc:
    method: auto              # the retrieval file given with --pairs-loc (hloc's NetVLAD top-50)
    num_matched: 50
matcher:
  name: lecot
  weights: bundled          # or an official model_best.pth
  ratio_threshold: 0.8      # the pruner sees what NN-ratio keeps
  do_mutual_check: true
  small_input: nn           # fewer than 32 candidates: kept unpruned
  decision: residual_or_logit  # residual to E below 1e-4 or first-block logit > 0, chosen on KITTI-2 (docs/results.md)
  inlier_threshold: 1.0e-4  # episym to the estimated E
  ransac: null
triangulation:
  max_epipolar_error: 4.0
localization:
  ransac_max_error: 12.0
  covisibility_clustering: false
evaluation:
  thresholds: aachen          # (0.25 m, 2°) / (0.5 m, 5°) / (5 m, 10°); 'paper' for (1 m, 10°)
