# HUGS's densifier (Kocabas et al., CVPR 2024); conf/method/hugs.yaml composes it.
# Its values are anisotropic's defaults: grad_threshold 2e-4, prune_opacity 0.005,
# max_world_size 0.1, max_gaussians 524288, anisotropy 2, extent 1 m (human.densify_extent).
defaults:
  - anisotropic
  - _self_
