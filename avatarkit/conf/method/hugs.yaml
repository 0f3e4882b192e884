# @package _global_
# HUGS (Kocabas et al., CVPR 2024): Gaussians on a twice-subdivided SMPL in the star pose,
# skinning weights decoded from a triplane and pulled toward the nearest SMPL weights.
# Numbers as the official code states them (NeuMan human); see docs/methods.md.
defaults:
  - override /data: synth_body
  - override /deformer: hugs
  - override /densifier: hugs

schedule:
  paper_iterations: 15000  # hugs_human.yaml num_steps 14998 (the loop runs 14,999); the synthetic presets run 3000
  densify_from: 3000       # densify_from_iter, densify_until_iter (15000: the default), densification_interval
  densify_every: 600
  opacity_reset_every: 0   # no human opacity reset (opacity_reset_interval is the scene's)
  # world-size pruning at every densification (all after 3000: prune_big_after's default);
  # SH +1 every 1000 steps: the default
  unscaled:
    lr_end: {means: 30000} # position_max_steps: 30,000 whatever the run's length

train:
  sh_degree: 0
  random_background: true
  densify_before_step: true  # gs_trainer.py: human_densification between backward and optimizer.step
  frame_order: epochs        # RandomIndexIterator: a shuffled pass over the frames
  refine_poses:            # hugs_trimlp.py create_body_pose / setup_optimizer: every training frame's
    enabled: true          # global_orient and body_pose, one 6-d tensor each, lr smpl_pose, constant, every step,
    lr: {global_orient: 1.0e-4, body_pose: 1.0e-4}  # in the one Adam (eps 1e-15); transl is never added
    rotation: 6d           # (its requires_grad check reads betas), so it stays the dataset's
    eps: 1.0e-15

lr:
  means: 3.2e-4            # position_init 1.6e-4 × smpl_spatial 2.0, no scene extent
  means_final: 3.2e-6      # position_final × smpl_spatial
  means_scale_by_extent: false
  # lr.extra: weight_source.planes, geometry and appearance 1e-3, weight_source.decoder 1e-4,
  # the deformer's own rates (Trimlp.learning_rates)

loss:                      # L1 0.8, D-SSIM 0.2: the defaults
  mask_normalised: true    # hugs/losses: l1_loss(pred, gt, mask) = Σ|pred − gt| / Σmask; D-SSIM × Σmask / (H·W)
