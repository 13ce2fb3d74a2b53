# Aachen Day-Night v1.0: what every configs/aachen/sift_*.yaml shares; each of them extends this file with its
# matcher section. On its own it is the default matcher, NN-ratio (as sift_nn-ratio.yaml).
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
triangulation:
  max_epipolar_error: 4.0
localization:
  ransac_max_error: 12.0
  covisibility_clustering: false
evaluation:
  thresholds: aachen          # (0.25 m, 2°) / (0.5 m, 5°) / (5 m, 10°); 'paper' for (1 m, 10°)
