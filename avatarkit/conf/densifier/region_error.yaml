# Seed essay, faces: densify where the per-region pixel error is; eyes and lips ~10x the skin's density.
name: region_error
grad_threshold: 2.0e-4    # sets the budget: as many as ADC's gradient rule would densify
percent_dense: 0.01
prune_opacity: 0.005
max_screen_size: 0.0     # 3DGS-family code: densification_postfix zeroes max_radii2D before the prune, so it never fires
max_world_size: 0.1
reset_opacity: 0.01
split_children: 2
split_shrink: 1.6
max_gaussians: 0
region_weights:           # density weight per region (body_models/regions.py); absent: 1
  skin: 1.0
  hair: 1.0
  eyes: 10.0
  lips: 10.0
  clothing: 1.0
  teeth: 1.0
  eyebrows: 1.0
  mouth: 1.0
