#!/usr/bin/env bash
# Creates .venv once and installs avatarkit (editable) with the test tools, the free Anny
# body model and the sweep launchers. CPU torch is pinned: an unpinned torch pulls a
# multi-GB CUDA build. A second run only checks that pyproject.toml has not changed.
set -euo pipefail
cd "$(dirname "$0")/.."
python=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$python" -m venv .venv
stamp=.venv/.avatarkit-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  .venv/bin/python -m pip install -q --disable-pip-version-check -e ".[dev,anny,sweeps,viewer]" torch==2.13.0
  # lpips only for its small linear-head weights and as a test reference; its torchvision
  # dependency does not import beside CPU torch, so it is installed without dependencies.
  .venv/bin/python -m pip install -q --disable-pip-version-check --no-deps "lpips>=0.1.4"
  # The cpu kernels (rasterizer, training loss), compiled once per checkout here rather than in the
  # first training step (numba keys its cache on the source files' paths and times).
  .venv/bin/python -m avatarkit.commands.precompile
  echo "$want" > "$stamp"
fi
