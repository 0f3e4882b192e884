# @package _global_
# GART's 2000-step PeopleSnapshot profile (profiles/people/people_1m.yaml): gart with a
# shorter schedule, pruning at opacity 0.1 and no opacity reset.
defaults:
  - /method/gart
  - _self_

method_name: gart_people_1m  # a name without the folder's slash (run files, exports)

schedule:
  paper_iterations: 2000  # TOTAL_steps; the synthetic presets run 3000 (train.iterations)
  # DENSIFY_START 100: gart's
  densify_until: 1500
  densify_every: 301
  prune_from: 100
  prune_every: 301
  opacity_reset_at: []
  sh_up_at: [1000]
  lr_start: {weight_source.correction: 500, weight_source.extra: 500, latent: 500}

densifier:
  prune_opacity: 0.1
  reset_opacity: 0.1
