# GART's densifier (Lei et al., CVPR 2024), profiles people_2m.yaml / zju_3m.yaml;
# conf/method/gart.yaml composes it (and sets its own pruning clock in schedule.*).
defaults:
  - adc
  - _self_

grad_threshold: 1.0e-4   # MAX_GRAD
extent: 0.5              # solver.py: model.densify(extent=0.5), not the camera extent
prune_opacity: 0.05      # OPACIT_PRUNE_TH (percent_dense 0.01 = PERCENT_DENSE, of this extent)
max_world_size: 0.0      # GART has no world-size prune (nor screen-size: prune_points(max_screen_size=1e10))
reset_opacity: 0.05      # OPACIT_RESET_VALUE, at schedule.opacity_reset_at
