# @package _global_
# Shrinks any run to seconds: quarter-size images, a few steps, no previews.
train:
  iterations: 4
  image_scale: 0.25
  log_every: 2
  preview_every: 0
  checkpoint_every: 4
