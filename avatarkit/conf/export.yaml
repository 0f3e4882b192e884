# avatarkit export run=DIR|FILE: world-space splats of one pose (INRIA 3DGS PLY, .splat),
# the posed body mesh, the whole avatar as an avatarkit avatar file, or the skinned avatar and
# a motion as a glTF (KHR_gaussian_splatting) and a web player (docs/export.md).
run: last              # a run folder, last (the newest run under outputs) or an avatar file
outputs: outputs
device: auto           # auto (CUDA when PyTorch sees one, else the CPU), cpu, cuda, cuda:N
format: ply            # ply | splat | mesh | avatar | gltf | web, or a list such as [ply,splat,mesh]
mesh_format: obj       # obj | ply | glb
# The pose: a timestep of a split, a frame of a pose file, or the canonical pose.
split: test
timestep: null         # null: the split's first timestep
pose_file: null        # npz of body-model arguments in smplx names, [T, D] each
pose_index: 0          # which frame of pose_file
canonical: false       # true: the rest pose with the subject's shape
out: null              # one format: the file; several: a stem; null: <run>/export/<pose>.<ext>
body_model_path: null  # an avatar file's body model file, if it moved
fps: 25                # gltf, web: frames a second of the motion (the split's timesteps or pose_file's rows)
web_modules: null      # web: a node_modules folder with the player's npm packages to copy (offline); null: CDN
defaults:
  - _self_
  - override hydra/job_logging: disabled

hydra:
  run:
    dir: .
  output_subdir: null
