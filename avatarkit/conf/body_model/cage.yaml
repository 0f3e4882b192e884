# A learned coarse cage around the subject's own body model (its file comes from the data).
name: cage
source: flame
model_path: null
num_vertices: 512
source_options: {}
