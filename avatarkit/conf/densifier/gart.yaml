# GART's densifier (Lei et al., CVPR 2024); conf/method/gart.yaml composes it.
name: adc
grad_threshold: 1.0e-4
prune_opacity: 0.1
max_screen_size: 0.0   # screen-size pruning disabled
max_world_size: 0.0
