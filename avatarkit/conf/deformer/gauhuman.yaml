# GauHuman's deformer (Hu & Liu, CVPR 2024); conf/method/gauhuman.yaml composes it.
defaults:
  - lbs                   # its weights: nearest (lbs's default)
  - _self_

weights:
  offsets: true           # the LBS-offset MLP
pose_refiner: true
canonical_pose: big
init_color: 0.4980392     # 127/255: the official random SH DC in [0, 1/255) through its uint8 point-cloud file
