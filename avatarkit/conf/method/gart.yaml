# @package _global_
# GART (Lei et al., CVPR 2024): canonical Gaussians in the Da-pose, skinned through a voxel
# grid of diffused SMPL weights with a learned correction and latent bones.
# Numbers as the official code states them (PeopleSnapshot "2m" profile); see docs/methods.md.
defaults:
  - override /data: synth_body
  - override /deformer: gart
  - override /densifier: gart

schedule:
  paper_iterations: 3000
  densify_from: 100
  densify_until: 2500
  densify_every: 401
  opacity_reset_every: 0  # none for PeopleSnapshot
  prune_big_after: 0
  sh_up_every: 1000

train:
  sh_degree: 1
  random_background: true

lr:
  means: 1.6e-4
  means_final: 1.6e-6
  quats: 5.0e-3
  scales: 5.0e-3
  opacities: 0.05
  sh_dc: 5.0e-3
  sh_rest: 2.5e-4
  extra:
    weight_source.correction: 1.0e-4
    weight_source.extra: 3.0e-5
    latent: 3.0e-5

loss:
  l1: 1.0
  ssim: 0.1
