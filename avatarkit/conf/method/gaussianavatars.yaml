# @package _global_
# GaussianAvatars (Qian et al., CVPR 2024): Gaussians bound to FLAME triangles.
# Numbers as the official code states them; see docs/methods.md.
defaults:
  - override /data: synth_head
  - override /deformer: triangle_binding
  - override /densifier: binding_aware

schedule:
  paper_iterations: 600000  # arguments/__init__.py iterations; the synthetic presets run 3000 (1/200)
  densify_from: 10000
  densify_until: 600000
  densify_every: 2000
  opacity_reset_every: 60000
  prune_big_after: 60000   # SH +1 every 1000 steps: the default
  floors: {densify_every: 100, opacity_reset_every: 1000, sh_up_every: 100}

train:
  densify_before_step: true # train.py: densify_and_prune and reset_opacity between backward and optimizer.step
  frame_order: epochs       # DataLoader(shuffle=True) over the training cameras
  refine_poses:             # flame_gaussian_model.py training_setup: every timestep's FLAME parameters,
    enabled: true           # one [T, k] tensor each, in the one Adam (eps 1e-15) from the first step
    lr: {global_orient: 1.0e-5, neck_pose: 1.0e-5, jaw_pose: 1.0e-5, leye_pose: 1.0e-5, reye_pose: 1.0e-5,
         transl: 1.0e-6, expression: 1.0e-3}  # flame_pose_lr (rotation, neck, jaw, eyes), flame_trans_lr, flame_expr_lr
    eps: 1.0e-15

lr:                         # quats 1e-3, opacities 0.05, SH 2.5e-3 and 1.25e-4: the defaults (3DGS's)
  means: 5.0e-3             # × camera extent, decaying over position_lr_max_steps 600,000 = the run's end
  means_final: 5.0e-5
  scales: 1.7e-2

loss:                       # L1 0.8, D-SSIM 0.2 (lambda_dssim): the defaults
  xyz_local: 0.01
  scale_local: 1.0
