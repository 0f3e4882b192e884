# HUGS's deformer (Kocabas et al., CVPR 2024); conf/method/hugs.yaml composes it.
name: lbs
weights: triplane
canonical_pose: star
shape_output: quaternion
init_count: 110210        # SMPL's 6,890 vertices subdivided twice (n_subdivision: 2), whatever the template
subdivisions: 0           # whole-mesh subdivisions instead (with init_count=0)
init_scale: edge
init_rotation: normal
init_opacity: 0.1
init_color: 0.6410474     # HUGS stores 0.5 as the SH DC coefficient: colour 0.5 + 0.5·SH_C0
triplane_resolution: 256
triplane_channels: 32
triplane_prefit_steps: 200
lbs_knn: 6
lbs_loss: 1000.0
