# Aachen Day-Night v1.0: SIFT + AdaLAM, kornia's handcrafted filter of every 1-NN match by local affine models on
# the keypoints' scales and orientations, no weights (--matcher AdaLAM); kornia's defaults written out, and no
# matches for a pair where no seed survives.
# python -m loc_pipeline.localize --config configs/aachen/sift_adalam.yaml --pairs-loc datasets/aachen/pairs-query-netvlad50.txt
extends: base.yaml
matcher:
  name: adalam
  area_ratio: 100                        # image area / seed circle area
  search_expansion: 4                    # neighbourhood radius / seed radius
  ransac_iters: 128
  min_inliers: 6
  min_confidence: 200
  orientation_difference_threshold: 30   # degrees; null turns the check off (and needs no oris)
  scale_rate_threshold: 1.5              # null turns the check off (and needs no scales)
  detected_scale_rate_threshold: 5
  refit: true
  force_seed_mnn: true                   # only mutual nearest neighbours seed
  no_seed_fallback: false                # no seed: no matches (true: kornia's ratio-test matches)
