# GauHuman: ADC gated by the KL divergence to the nearest neighbour, merging, body-distance pruning.
name: kl
grad_threshold: 2.0e-4
percent_dense: 0.01
prune_opacity: 0.005
max_screen_size: 0.0     # 3DGS-family code: densification_postfix zeroes max_radii2D before the prune, so it never fires
max_world_size: 0.1
reset_opacity: 0.01
split_children: 2
split_shrink: 1.6
max_gaussians: 0
kl_split: 0.4             # clone/split only if KL to the nearest neighbour > this
kl_merge: 0.1             # merge small high-gradient Gaussians with KL < this
merge_scale: 0.8          # merged scale = first's scale / this
max_body_distance: 0.05   # metres to the nearest canonical body vertex; 0 disables
clone_sample: true        # clones drawn from the parent Gaussian, as GauHuman's code does
