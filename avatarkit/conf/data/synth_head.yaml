# @package _global_
# The embedded default: a synthetic FLAME head generated on first use and cached.
# A tiny subject needs a short run, so this preset also sets the run's length.
defaults:
  - /dataset/synth@data
  - _self_

# data.kind: head, the default
train:
  iterations: 3000
