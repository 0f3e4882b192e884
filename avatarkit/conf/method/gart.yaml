# @package _global_
# GART (Lei et al., CVPR 2024): canonical Gaussians in the Da-pose, skinned through a voxel
# grid of diffused SMPL weights with a learned correction and latent bones.
# Numbers as the official code states them: the 3000-step profiles people_2m.yaml and
# zju_3m.yaml (they differ only in the k-NN std terms and the ZJU background), solver.py and
# lib_gart/; see docs/methods.md. method=gart/people_1m and gart/people_30s are the shorter
# PeopleSnapshot profiles.
defaults:
  - override /data: synth_body
  - override /deformer: gart
  - override /densifier: gart

schedule:
  paper_iterations: 3000  # TOTAL_steps; the synthetic presets also run 3000 (train.iterations)
  densify_from: 100       # DENSIFY_START, DENSIFY_END, DENSIFY_INTERVAL
  densify_until: 2500
  densify_every: 401
  prune_from: 200         # PRUNE_START, PRUNE_INTERVAL: pruning also after densification ends
  prune_every: 401
  opacity_reset_every: 0
  opacity_reset_at: [2002]  # RESET_OPACITY_STEPS, to OPACIT_RESET_VALUE (densifier.reset_opacity)
  prune_big_after: 0
  sh_up_every: 0
  sh_up_at: [2000]        # INCREASE_SPH_STEP, up to MAX_SPH_ORDER 1 (train.sh_degree)
  lr_start:               # W_START_STEP, POSE_OPTIMIZE_START_STEP: the interval lr is 0 before
    weight_source.correction: 1500
    weight_source.extra: 1500
    latent: 1500

train:
  sh_degree: 1
  random_background: true  # RAND_BG_FLAG
  refine_poses:            # solver.py _get_pose_optimizer: every training frame's root, body pose and translation
    enabled: true          # (data_provider.py: one [T, ...] tensor each), in an Adam of their own
    lr: {global_orient: 1.0e-4, body_pose: 1.0e-4, transl: 1.0e-4}  # POSE_R_BASE_LR, POSE_R_REST_LR, POSE_T_LR
    from_step: 1501        # stepped when its 0-based step > POSE_OPTIMIZE_START_STEP 1500: from the 1502nd step;
                           # eps: torch.optim.Adam's default 1e-8, the default here

lr:
  eps: 1.0e-8              # solver.py builds its Adam without eps: PyTorch's default
  # LR_P 1.6e-4 decaying to LR_P_FINAL 1.6e-6 over TOTAL_steps, LR_S 5e-3 and LR_O 0.05 are
  # the defaults (lr.means, means_final, scales, opacities); LR_P is not multiplied by a scene extent:
  means_scale_by_extent: false
  quats: 5.0e-3
  sh_dc: 5.0e-3
  sh_rest: 2.5e-4          # LR_SPH / 20
  # LR_W 1e-4 (weight_source.correction), LR_W_REST 3e-5 (weight_source.extra) and
  # LR_W_REST_BONES 3e-5, constant (latent): the deformer's own rates (LBS.learning_rates)
  extra_final:             # decaying from W_START_STEP to TOTAL_steps
    weight_source.correction: 1.0e-5  # LR_W_FINAL
    weight_source.extra: 3.0e-6       # LR_W_REST_FINAL

loss:
  l1: 1.0
  ssim: 0.1                # LAMBDA_SSIM
  box_crop_pad: 20         # BOX_CROP_PAD, pixels of the training image
