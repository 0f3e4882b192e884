# @package _global_
# GART's 1000-step PeopleSnapshot profile (profiles/people/people_30s.yaml): gart with a
# shorter schedule, pruning at opacity 0.1 and no opacity reset.
defaults:
  - /method/gart
  - _self_

method_name: gart_people_30s  # a name without the folder's slash (run files, exports)

schedule:
  paper_iterations: 1000  # TOTAL_steps; the synthetic presets run 3000 (train.iterations)
  # DENSIFY_START 100: gart's
  densify_until: 800
  densify_every: 201
  prune_from: 100
  prune_every: 201
  opacity_reset_at: []
  sh_up_at: [500]
  lr_start: {weight_source.correction: 500, weight_source.extra: 500, latent: 500}

densifier:
  prune_opacity: 0.1
  reset_opacity: 0.1
