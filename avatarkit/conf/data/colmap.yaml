# A multi-view capture calibrated by COLMAP (`avatarkit preprocess` writes this layout).
name: colmap
root: ???
model: sparse/0
images: images
masks: masks
params: smpl_params.npz
splits: {}              # e.g. +data.splits.val={cameras:[cam03]} +data.splits.test={frames:[40,null,1]}
undistort: true
background: [1.0, 1.0, 1.0]
cache_mb: 512
