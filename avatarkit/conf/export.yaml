# avatarkit export run=DIR: a posed frame as a world-space INRIA 3DGS PLY.
run: last
outputs: outputs
split: test
timestep: null         # null: the split's first timestep
out: null              # null: <run>/export/<split>_<timestep>.ply
defaults:
  - _self_
  - override hydra/job_logging: disabled

hydra:
  run:
    dir: .
  output_subdir: null
