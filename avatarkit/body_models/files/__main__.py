"""``python -m avatarkit.body_models.files {flame|smpl} PATH``: writes the Anny-derived
default model file of that kind to PATH, in a process of its own (see
``default_model_file``)."""

import sys

from avatarkit.body_models.files import DEFAULT_FILES
from avatarkit.errors import AvatarkitError

if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] not in DEFAULT_FILES:
        sys.exit(f"usage: python -m avatarkit.body_models.files {{{'|'.join(DEFAULT_FILES)}}} PATH")
    try:
        DEFAULT_FILES[sys.argv[1]][0](sys.argv[2], variant="anny")
    except AvatarkitError as e:
        sys.exit(f"avatarkit: {e}")
