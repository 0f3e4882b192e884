# NeRSemble as prepared for GaussianAvatars (transforms_*.json + per-timestep FLAME npz).
defaults:
  - /dataset/nersemble@_here_
  - _self_

root: ???
