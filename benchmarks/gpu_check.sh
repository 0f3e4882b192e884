#!/usr/bin/env bash
# GPU check of the rasterizers, in one go (about 2-4 minutes on one H100):
#   1. the gsplat-vs-torch parity tests (pytest -m cuda),
#   2. forward and forward+backward timings of gsplat and the torch backend on the GPU.
# Run from the repository root on a CUDA machine where gsplat is installed
# (pip install 'avatarkit[cuda]'); a gsplat built from source JIT-compiles its kernels on
# first import, which can take longer than the rest of this script.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python}"
[ -x .venv/bin/python ] && PY="${PYTHON:-.venv/bin/python}"

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
"$PY" - <<'PY'
import sys, torch
if not torch.cuda.is_available():
    sys.exit("gpu_check: PyTorch sees no CUDA device")
try:
    import gsplat
except ImportError:
    sys.exit("gpu_check: gsplat is not installed (pip install 'avatarkit[cuda]')")
print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, gsplat {gsplat.__version__}, {torch.cuda.get_device_name()}")
PY

echo "== parity tests (gsplat vs torch on the GPU)"
timeout 240 "$PY" -m pytest tests/rasterizers/test_rasterizer_gsplat.py tests/rasterizers/test_rasterizer_registry.py -q -rs

echo "== GPU timings"
timeout 180 "$PY" benchmarks/bench_rasterizer.py --device cuda --backends gsplat torch --repeats 20 --no-write
