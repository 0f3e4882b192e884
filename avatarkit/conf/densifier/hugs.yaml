# HUGS's densifier (Kocabas et al., CVPR 2024); conf/method/hugs.yaml composes it.
name: anisotropic
grad_threshold: 2.0e-4
prune_opacity: 0.005
max_screen_size: 0.0     # 3DGS-family code: densification_postfix zeroes max_radii2D before the prune, so it never fires
max_world_size: 0.1
max_gaussians: 524288
anisotropy: 2.0
extent: 1.0               # human.densify_extent: size thresholds in metres, not the camera extent
