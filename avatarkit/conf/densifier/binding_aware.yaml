name: binding_aware
grad_threshold: 2.0e-4
percent_dense: 0.01
prune_opacity: 0.005
max_screen_size: 0.0     # 3DGS-family code: densification_postfix zeroes max_radii2D before the prune, so it never fires
max_world_size: 0.1
reset_opacity: 0.01
split_children: 2
split_shrink: 1.6
max_gaussians: 0
