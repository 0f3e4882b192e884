# HUGS's deformer (Kocabas et al., CVPR 2024); conf/method/hugs.yaml composes it.
name: lbs
weights: triplane
canonical_pose: star
shape_output: quaternion
subdivisions: 2
init_scale: edge
init_rotation: normal
init_opacity: 0.1
init_color: grey
triplane_resolution: 256
triplane_channels: 32
triplane_prefit_steps: 200
lbs_knn: 6
lbs_loss: 1000.0
