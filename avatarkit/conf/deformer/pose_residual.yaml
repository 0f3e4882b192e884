# LBS plus a pose-conditioned MLP of per-Gaussian residuals, zero at initialisation.
name: pose_residual
weights: nearest          # nearest (GauHuman) | voxel (GART) | triplane (HUGS)
canonical_pose: rest      # rest | da (GART) | star (HUGS) | big (GauHuman)
shape_output: covariance  # covariance: Σ = TΣTᵀ precomputed | quaternion: blended frame → quaternion
sh_in_frame: false        # GART: SH evaluated in each Gaussian's posed frame
subdivisions: 0           # midpoint subdivisions of the canonical mesh before placing one Gaussian per vertex
init_count: 0             # > 0: subdivide to this many vertices instead (the largest faces last)
init_scale: knn           # knn | area | edge
init_rotation: identity   # identity | normal
init_opacity: 0.1
init_color: random        # random | a grey level in [0, 1]
weight_offsets: false
voxel_resolution: 64
voxel_knn: 30
voxel_smoothing: 30
voxel_tv: 0.0
voxel_correction: 0.0
latent_bones: 0
latent_tv: 0.0
latent_magnitude: 0.0
triplane_resolution: 256
triplane_channels: 32
triplane_prefit_steps: 200
lbs_knn: 6                # HUGS: k of the top-k weight target
lbs_loss: 0.0
pose_refiner: false
knn_std_q: 0.0
knn_std_s: 0.0
knn_std_o: 0.0
knn_std_color: 0.0
knn_std_sh: 0.0
knn_std_k: 3               # neighbours, the Gaussian itself included
small_scale: 0.0
residual_freqs: 6
residual_width: 128
