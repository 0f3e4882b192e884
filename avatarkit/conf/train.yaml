# avatarkit train: the defaults every method starts from. A method file (conf/method/)
# holds only what differs; any group or key can be overridden on the command line.
defaults:
  - _self_
  - data: synth_head
  - body_model: auto
  - deformer: triangle_binding
  - densifier: adc
  - rasterizer: cpu
  - method: gaussianavatars
  - debug: null

method_name: ${hydra:runtime.choices.method}
subject: ${hydra:runtime.choices.data}
seed: 0
resume: null            # a run folder (or "last") to continue from its newest checkpoint
init_from: null         # an avatar file (avatarkit export format=avatar) to start a new run from
outputs: outputs

train:
  iterations: null        # null: the method's paper length (schedule.paper_iterations)
  sh_degree: 3
  image_scale: 1.0        # resize images (and intrinsics) by this factor
  log_every: 50
  preview_every: 500      # 0: no preview images
  checkpoint_every: 1000
  on_nonfinite: stop      # NaN/Inf in loss, gradient or parameter: stop | rollback (to the last checkpoint)
  rollback_lr_factor: 0.5
  random_background: false  # GART/HUGS: a random background colour every step (needs masks)

# Step numbers as the paper's code states them. Learning-rate groups are named `means` or by
# an lr.extra prefix.
schedule:
  paper_iterations: 30000   # the official run's length (3DGS: 30,000)
  # --- Scaled: a run of train.iterations steps multiplies each step number below by
  # train.iterations / paper_iterations, then applies `floors`, so a shorter run keeps the
  # recipe's proportions.
  densify_from: 500         # densify when densify_from < step < densify_until, every densify_every
  densify_until: 15000
  densify_every: 100
  prune_from: 0             # pruning on its own clock (GART): when prune_from < step, every prune_every
  prune_every: 0            # 0: prune whenever densifying
  opacity_reset_every: 3000 # 0: never
  opacity_reset_at: []      # further opacity resets after exactly these steps
  prune_big_after: 3000     # world/screen-size pruning after this step
  sh_up_every: 1000         # SH degree +1 every this many steps; 0: only at sh_up_at
  sh_up_at: []              # SH degree +1 at each of these steps
  lr_start: {}              # lr group -> step before which its rate is 0
  lr_end: {}                # lr group -> step where its decay reaches the final rate; absent: the run's end
  floors: {}
  # --- Never scaled: horizons the official code states in steps whatever the run's length
  # (3DGS's position_lr_max_steps = 30,000 while GauHuman trains 1,200 steps and HUGS
  # 15,000). A horizon equal to the official run's own length is the run's end, above.
  unscaled:
    lr_end: {}              # lr group -> step where its decay reaches the final rate

lr:
  means: 1.6e-4
  means_final: 1.6e-6
  means_scale_by_extent: true
  quats: 1.0e-3
  scales: 5.0e-3
  opacities: 0.05
  sh_dc: 2.5e-3
  sh_rest: 1.25e-4
  eps: 1.0e-15
  body: 1.0e-4            # trainable parts of the body model (the cage's offsets)
  extra: {}               # deformer networks by parameter prefix: their (initial) rates
  extra_final: {}         # lr.extra groups that decay log-linearly (schedule.lr_start..lr_end): final rates

loss:
  l1: 0.8
  ssim: 0.2
  mask_normalised: false  # HUGS: L1 summed over the image / the mask's sum; D-SSIM x the mask's area share
  box_crop_pad: 0         # GART: > 0 computes the losses on the mask's bounding box grown by this many pixels
  xyz_local: 0.0
  xyz_local_threshold: 1.0
  scale_local: 0.0
  scale_local_threshold: 0.6
  mask: 0.0               # GauHuman: L2 between the rendered alpha and the mask

render:
  rasterize_mode: classic
  near_plane: 0.01
  far_plane: 100.0

hydra:
  callbacks:
    run_folder:  # refuses a non-empty run folder before Hydra writes into it
      _target_: avatarkit.commands.run_folder.RunFolderGuard
  run:
    dir: ${outputs}/${hydra:runtime.choices.method}/${hydra:runtime.choices.data}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${outputs}/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra:runtime.choices.method}_${hydra:runtime.choices.data}
  job:
    chdir: false
