name: smpl
model_path: null
