#!/usr/bin/env bash
# The main job on the embedded default: installs, trains GaussianAvatars on the synthetic
# head (generated on first use, then cached), evaluates novel view and novel pose, exports
# a posed frame as a 3DGS PLY. Extra arguments go to `avatarkit train`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/install.sh
.venv/bin/avatarkit train method=gaussianavatars "$@"
.venv/bin/avatarkit eval run=last
.venv/bin/avatarkit export run=last
