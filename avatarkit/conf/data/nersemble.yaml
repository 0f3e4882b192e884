# NeRSemble as prepared for GaussianAvatars (transforms_*.json + per-timestep FLAME npz).
name: nersemble
root: ???
background: [1.0, 1.0, 1.0]
cache_mb: 512
