# Anny, the free MakeHuman-based body (pip install 'avatarkit[anny]'), driven by the
# dataset's SMPL or FLAME parameters (see avatarkit/body_models/anny.py).
name: anny
params: auto          # auto: the dataset's kind | native | smpl | flame
topology: auto        # auto: head for flame parameters, body otherwise | body | head
facial_actions: null  # null: on for flame parameters
local_changes: none
model_path: null      # null: the dataset's model file (its shape space where it is Anny-derived)
