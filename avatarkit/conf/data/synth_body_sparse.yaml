# @package _global_
# The synthetic body seen by four training cameras 90 degrees apart (ring cameras 0, 3, 6,
# 9 of 12), the sparse-view regime of monocular-to-few-camera captures. The novel-view
# cameras (4, 7) and the novel-pose frames are those of synth_body, so the two compare.
defaults:
  - synth_body
  - _self_

data:
  train_cameras: [0, 3, 6, 9]
