# HUGS's densifier (Kocabas et al., CVPR 2024); conf/method/hugs.yaml composes it.
name: anisotropic
grad_threshold: 2.0e-4
prune_opacity: 0.005
max_screen_size: 20.0
max_world_size: 0.1
max_gaussians: 524288
anisotropy: 2.0
