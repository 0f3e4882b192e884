# A SLURM cluster through hydra-submitit-launcher: `avatarkit train -m hydra/launcher=slurm ...`.
# Every key can be overridden (hydra.launcher.partition=gpu-long); `hydra/launcher=submitit_slurm`
# gives the plugin's own defaults instead. Logs go to <sweep dir>/.submitit/<job id>/.
# `hydra/launcher=submitit_local` runs the same submission path on this machine.
defaults:
  - submitit_slurm

partition: gpu               # the queue (sinfo lists them)
gpus_per_node: 1             # one run per GPU
tasks_per_node: 1
cpus_per_task: 8             # data loading and the CPU side of the rasterizer
mem_gb: 32                   # host memory per job
timeout_min: 240             # wall time per job: set it above the run's training time
array_parallelism: 16        # at most this many jobs of the sweep run at once
max_num_timeout: 0           # a requeued job would train again from step 0; continue a
                             # timed-out run with `avatarkit train resume=<run dir>` instead
name: ${hydra.job.name}
constraint: null             # e.g. a100
account: null
qos: null
comment: null
additional_parameters: {}    # any other sbatch option, e.g. {mail-type: END}
setup: []                    # shell lines run before the job, e.g. ["source .venv/bin/activate"]
