# avatarkit view run=DIR|FILE: a web viewer (viser) that renders the avatar on this machine.
run: last              # a run folder, last, an avatar file, or a 3DGS .ply (shown static)
outputs: outputs
device: auto           # auto (CUDA when PyTorch sees one, else the CPU), cpu, cuda, cuda:N
split: all             # the sequence the frame slider plays: a split, or all timesteps
pose_file: null        # ... or an npz of body-model arguments (smplx names, [T, D])
camera: null           # the dataset camera the view starts from (null: the first)
host: 127.0.0.1        # 0.0.0.0 serves other machines too
port: 8080
fps: 10                # playback rate
max_size: 512          # longest side of the rendered image, in pixels
expressions: 10        # expression sliders (at most the body model's count)
backend: null          # a registered rasterizer instead of the run's (cpu, torch, gsplat)
body_model_path: null  # an avatar file's body model file, if it moved
defaults:
  - _self_
  - override hydra/job_logging: disabled

hydra:
  run:
    dir: .
  output_subdir: null
