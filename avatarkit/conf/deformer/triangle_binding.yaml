name: triangle_binding
gaussians_per_face: 1
init_opacity: 0.1
init_scale: 1.0
