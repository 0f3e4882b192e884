# A learned coarse cage around the subject's own body model (its file comes from the data).
name: cage
source: auto          # auto: the dataset's kind (flame for heads, smpl for bodies) | flame | smpl | anny
model_path: null
num_vertices: 512
source_options: {}
