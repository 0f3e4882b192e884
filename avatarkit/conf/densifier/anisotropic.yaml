# HUGS: ADC in which only anisotropic Gaussians split, with a cap and no opacity reset.
name: anisotropic
grad_threshold: 2.0e-4
percent_dense: 0.01
prune_opacity: 0.005
max_screen_size: 0.0     # 3DGS-family code: densification_postfix zeroes max_radii2D before the prune, so it never fires
max_world_size: 0.1
reset_opacity: 0.0        # HUGS resets no human opacity
split_children: 2
split_shrink: 1.6
max_gaussians: 524288
anisotropy: 2.0           # split only if the largest scale >= this x the median of its three
extent: 1.0               # human.densify_extent: size thresholds in metres, not the camera extent
