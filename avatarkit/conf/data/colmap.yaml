# A multi-view capture calibrated by COLMAP (`avatarkit preprocess` writes this layout).
defaults:
  - /dataset/colmap@_here_
  - _self_

root: ???
splits:                 # null: train on all cameras and frames; e.g. data.splits.val.cameras=[cam03]
  train: {cameras: null, frames: null}
  val: {cameras: null, frames: null}
  test: {cameras: null, frames: null}   # e.g. data.splits.test.frames=[40,null,1] (held out of train)
