# GauHuman's densifier (Hu & Liu, CVPR 2024); conf/method/gauhuman.yaml composes it.
name: kl
grad_threshold: 2.0e-4
prune_opacity: 0.005
kl_split: 0.4
kl_merge: 0.1
max_body_distance: 0.05
max_screen_size: 0.0     # 3DGS-family code: densification_postfix zeroes max_radii2D before the prune, so it never fires
