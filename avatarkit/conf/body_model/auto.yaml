# The dataset's own body model: smpl for bodies, flame for heads, from the file it ships
# (or model_path). Every method defaults to it, so one sweep can span bodies and heads.
name: auto
model_path: null
