# avatarkit render run=DIR|FILE: an MP4 video (and PNG frames, EXR depth + alpha) of an avatar.
run: last              # a run folder, last (the newest run under outputs) or an avatar file
outputs: outputs
device: auto           # auto (CUDA when PyTorch sees one, else the CPU), cpu, cuda, cuda:N
mode: motion           # motion: a sequence through one camera
                       # turntable: one pose, the camera orbiting about the vertical axis
                       # compare: every frame of a split beside its ground-truth image
split: test            # motion/compare: the split (all: every timestep); turntable: the pose's split
pose_file: null        # motion: play this npz of body-model arguments (smplx names, [T, D]) instead
pose_index: 0          # turntable: the frame of pose_file
timestep: null         # turntable: the split's timestep (null: its first)
canonical: false       # turntable: the rest pose
camera: null           # motion/turntable: a dataset camera index (null: the split's first camera)
frames: 60             # turntable: frames in one revolution
fps: 25
scale: 1.0             # image size relative to the dataset's
max_frames: 0          # 0: every frame
video: true            # <out>/<name>.mp4 (OpenCV mp4v)
png: false             # <out>/png/NNNNN.png (straight RGBA; compare: ground truth | render, opaque)
exr: false             # <out>/exr/NNNNN.exr: float channels Z (expected depth) and A, camera in the header
out: null              # folder; null: <run>/render/<name>/
backend: null          # a registered rasterizer instead of the run's (cpu, torch, gsplat)
body_model_path: null  # an avatar file's body model file, if it moved
defaults:
  - _self_
  - override hydra/job_logging: disabled

hydra:
  run:
    dir: .
  output_subdir: null
