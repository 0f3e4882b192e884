# GauHuman's deformer (Hu & Liu, CVPR 2024); conf/method/gauhuman.yaml composes it.
name: lbs
weights: nearest
weight_offsets: true
pose_refiner: true
canonical_pose: big
shape_output: covariance
init_scale: knn
init_rotation: identity
init_opacity: 0.1
init_color: 0.4980392     # 127/255: the official random SH DC in [0, 1/255) through its uint8 point-cloud file
