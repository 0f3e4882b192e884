# GART's deformer (Lei et al., CVPR 2024); conf/method/gart.yaml composes it.
# Values of the official profiles people_2m.yaml / zju_3m.yaml (docs/methods.md, "Recipe (deformer)").
defaults:
  - lbs
  - override weights: voxel
  - _self_

canonical_pose: da
sh_in_frame: true
init_scale: area
init_rotation: normal
init_opacity: 0.99
init_color: 0.5           # SH DC zero: colour = SH + 0.5
weights:                  # resolution 64, knn 30, smoothing 30: the voxel source's defaults
  tv: 0.3                 # LAMBDA_STD_W
  magnitude: 0.3          # LAMBDA_W_NORM
  latent_bones: 4
  latent_tv: 0.5          # LAMBDA_STD_W_REST
  latent_magnitude: 0.3   # LAMBDA_W_REST_NORM
knn_std_q: 0.001          # LAMBDA_STD_{Q,S,O,CD,CH}: 0.001 (people), 0.01 (zju)
knn_std_s: 0.001
knn_std_o: 0.001
knn_std_color: 0.001
knn_std_sh: 0.001
small_scale: 0.05         # knn_std_k 3 (CANONICAL_SPACE_REG_K: 3 people, 6 zju): the default
