# @package _global_
# PeopleSnapshot as preprocessed by InstantAvatar (cameras.npz, images/, masks/*.npy, poses).
# Splits: the subject's published frame ranges (subject: auto reads the root folder's name).
defaults:
  - /dataset/peoplesnapshot@data
  - _self_

data:
  root: ???
  splits:                 # null: the subject's; [start, stop, step], stop exclusive, e.g. data.splits.train=[0,100,2]
    train: null
    val: null
    test: null
  # background: white, the default, as GART's PeopleSnapshot profiles have it (people_*.yaml
  # leave DEFAULT_BG at its [1,1,1] default; training draws a random one) and the InstantAvatar
  # protocol scores it. GauHuman's method config sets black, its code's background on every dataset.
# One camera: 3DGS's camera extent is 0 and would zero the position learning rate. GauHuman's
# loader uses a radius of 1 for a single view; unscaled learning rates are the same thing.
lr:
  means_scale_by_extent: false
