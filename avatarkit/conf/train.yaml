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

# Iteration numbers as the paper's code states them; a run of train.iterations steps
# scales them all by train.iterations / paper_iterations, then applies the floors.
schedule:
  paper_iterations: 30000
  densify_from: 500
  densify_until: 15000
  densify_every: 100
  opacity_reset_every: 3000
  prune_big_after: 3000
  sh_up_every: 1000
  floors: {}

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
  extra: {}

loss:
  l1: 0.8
  ssim: 0.2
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
