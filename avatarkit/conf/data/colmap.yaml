# A multi-view capture calibrated by COLMAP (`avatarkit preprocess` writes this layout).
name: colmap
root: ???
model: sparse/0
images: images
masks: masks
params: smpl_params.npz
splits:                 # null: train on all cameras and frames; e.g. data.splits.val.cameras=[cam03]
  train: {cameras: null, frames: null}
  val: {cameras: null, frames: null}
  test: {cameras: null, frames: null}   # e.g. data.splits.test.frames=[40,null,1] (held out of train)
undistort: true
background: [1.0, 1.0, 1.0]
cache_mb: 512
