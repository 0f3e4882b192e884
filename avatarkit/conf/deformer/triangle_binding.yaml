name: triangle_binding
gaussians_per_face: 1
init_opacity: 0.1
init_scale: 1.0
parameterisation: offset  # offset (official: from the centroid in units of k) | barycentric (u, v, h along the normal)
floater_threshold: 0.0    # > 0: Gaussians with |h| above it (units of k) turn by a pose-conditioned MLP
floater_width: 32
