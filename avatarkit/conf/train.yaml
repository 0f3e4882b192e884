# avatarkit train: the defaults every method starts from. A method file (conf/method/)
# holds only what differs; any group or key can be overridden on the command line.
defaults:
  # The defaults of train, schedule, lr and loss: the dataclasses TrainSettings, PaperSchedule,
  # LearningRates (engine/trainer.py, engine/schedule.py) and LossConfig (engine/losses.py);
  # docs/configuration.md. `avatarkit train --cfg job` prints every value.
  - settings/train
  - settings/schedule
  - settings/lr
  - settings/loss
  - _self_
  - data: synth_head
  - body_model: auto
  - deformer: triangle_binding
  - densifier: adc
  - rasterizer: auto
  - method: gaussianavatars
  - debug: null

method_name: ${hydra:runtime.choices.method}
subject: ${hydra:runtime.choices.data}
seed: 0
device: auto            # auto (CUDA when PyTorch sees one, else the CPU), cpu, cuda, cuda:N
resume: null            # a run folder (or "last") to continue from its newest checkpoint
init_from: null         # an avatar file (avatarkit export format=avatar) to start a new run from
outputs: outputs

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
