# HUGS's deformer with every attribute stored per Gaussian (HUGS's hugs_wo_trimlp): an option,
# `method=hugs deformer=hugs_per_gaussian`; the method's own is conf/deformer/hugs.yaml (trimlp).
defaults:
  - lbs
  - override weights: triplane
  - _self_

canonical_pose: star
shape_output: quaternion
init_count: 110210        # SMPL's 6,890 vertices subdivided twice (n_subdivision: 2), whatever the template
init_scale: edge_pairs        # hugs_trimlp.py initialize: the first two incident edges (trimesh edges_unique order)
init_rotation: normal
init_color: 0.6410474     # HUGS stores 0.5 as the SH DC coefficient: colour 0.5 + 0.5·SH_C0
lbs_loss: 1000.0          # lbs_knn 6 and the triplane's 256 × 32 planes: the defaults
