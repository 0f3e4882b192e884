# @package _global_
# The embedded default: a synthetic SMPL body generated on first use and cached.
# A tiny subject needs a short run, so this preset also sets the run's length.
defaults:
  - /dataset/synth@data
  - _self_

data:
  kind: body
train:
  iterations: 3000
