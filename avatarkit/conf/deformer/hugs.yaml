# HUGS's deformer (Kocabas et al., CVPR 2024); conf/method/hugs.yaml composes it. Its
# "trimlp": only positions are stored, every other attribute is decoded from the triplane
# (avatarkit/deformers/trimlp.py); deformer=hugs_per_gaussian stores them per Gaussian.
defaults:
  - trimlp
  - override weights: triplane
  - _self_

canonical_pose: star
init_count: 110210        # SMPL's 6,890 vertices subdivided twice (n_subdivision: 2), whatever the template
init_scale: edge_pairs        # hugs_trimlp.py initialize: the first two incident edges (trimesh edges_unique order)
init_rotation: normal
init_color: 0.6410474     # HUGS stores 0.5 as the SH DC coefficient: colour 0.5 + 0.5·SH_C0
lbs_loss: 1000.0          # lbs_knn 6 and the triplane's 256 × 32 planes: the defaults
# prefit_steps 7000: optimize_init's, the default
