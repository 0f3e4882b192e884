# @package _global_
# ZJU-MoCap (original or InstantNVR's refined release): annots.npy, images, masks, SMPL per frame.
defaults:
  - /dataset/zjumocap@data
  - _self_

data:
  root: ???
  splits:                 # null: the protocol's; e.g. data.splits.train.cameras=[0,6,12,18]
    train: {cameras: null, frames: null}
    val: {cameras: null, frames: null}
    test: {cameras: null, frames: null}
  smpl_model: ${oc.select:body_model.model_path,null}   # for the Rh/Th conversion; null: <root>/body_model/
  # Black, as every official body code has it on ZJU-MoCap: GART zju_3m.yaml DEFAULT_BG
  # [0,0,0], GauHuman (no --white_background; its method config sets black everywhere);
  # HUGS has no ZJU recipe and validates on black. GaussianAvatars has no body recipe.
  background: [0.0, 0.0, 0.0]
# Both protocols train on one camera: 3DGS's camera extent is 0 and would zero the position
# learning rate. GauHuman's loader uses a radius of 1 for a single view; unscaled learning
# rates are the same thing. With several training cameras set it back to true.
lr:
  means_scale_by_extent: false
