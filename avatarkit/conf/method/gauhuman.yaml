# @package _global_
# GauHuman (Hu & Liu, CVPR 2024): 3DGS Gaussians on SMPL vertices in the big pose, skinned
# by nearest-vertex weights with a learned log-offset MLP and a pose-refinement MLP.
# Numbers as the official code states them (ZJU-MoCap); see docs/methods.md.
defaults:
  - override /data: synth_body
  - override /deformer: gauhuman
  - override /densifier: gauhuman

schedule:
  paper_iterations: 1200   # train_zju_mocap_refine.sh --iterations 1200; the synthetic presets run 3000
  densify_from: 400
  densify_until: 1000      # densification_interval 100, size pruning after 3000 and SH +1 every 1000: the defaults
  opacity_reset_every: 0   # starts after 3000 steps in the official code: never within 1200
  unscaled:
    lr_end: {means: 30000} # position_lr_max_steps: at step 1200 the rate is 0.01^(1200/30000) = 0.83× its start

data:
  background: [0.0, 0.0, 0.0]

train:                     # sh_degree 3: the default
  densify_before_step: true  # train.py (3DGS's loop): densify_and_prune between backward and optimizer.step
  frame_order: epochs        # 3DGS's viewpoint stack: pop a random camera until the stack is empty

# lr.extra: weight_source.offsets and refiner 5e-5, the deformer's own rates (LBS.learning_rates)

loss:
  l1: 1.0
  ssim: 0.01
  mask: 0.1
  body_box_margin: 0.05    # train.py: L1 and mask L2 inside bound_mask (the SMPL box ± 0.05 m, dataset_readers.py), SSIM on its boundingRect
