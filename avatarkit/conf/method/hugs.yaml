# @package _global_
# HUGS (Kocabas et al., CVPR 2024): Gaussians on a twice-subdivided SMPL in the star pose,
# skinning weights decoded from a triplane and pulled toward the nearest SMPL weights.
# Numbers as the official code states them (NeuMan human); see docs/methods.md.
defaults:
  - override /data: synth_body
  - override /deformer: hugs
  - override /densifier: hugs

schedule:
  paper_iterations: 15000
  densify_from: 3000
  densify_until: 15000
  densify_every: 600
  opacity_reset_every: 0  # no human opacity reset
  prune_big_after: 3000
  sh_up_every: 1000

train:
  sh_degree: 0
  random_background: true

lr:
  means: 3.2e-4            # 1.6e-4 × 2
  means_final: 3.2e-6
  extra:
    weight_source.planes: 1.0e-3
    weight_source.decoder: 1.0e-4

loss:
  l1: 0.8
  ssim: 0.2
