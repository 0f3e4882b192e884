# @package _global_
# The embedded default: a synthetic SMPL body generated on first use and cached.
# A tiny subject needs a short run, so this preset also sets the run's length.
data:
  name: synth
  kind: body
  seed: 0
  resolution: 128
  n_cameras: null
  n_frames: null
  variant: default
  background: [1.0, 1.0, 1.0]
  cache_mb: 512
train:
  iterations: 3000
