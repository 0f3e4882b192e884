#!/usr/bin/env bash
# GPU check of the rasterizers in one go, on a CUDA machine, in under five minutes:
#   1. installs what is missing (avatarkit's dependencies, gsplat, pytest) with torch pinned
#      to the build already installed, so pip never swaps the machine's CUDA torch for
#      another; an offline machine points WHEELS at a folder of wheels instead;
#   2. builds gsplat's CUDA extension for this GPU's architecture only (gsplat from PyPI
#      compiles its kernels on first use; a prebuilt wheel skips this step);
#   3. runs the gsplat-vs-torch parity tests and the registry contract on the GPU;
#   4. times gsplat and the torch backend on the GPU (benchmarks/bench_rasterizer.py).
#
#   bash benchmarks/gpu_check.sh                 # PYTHON=python3 by default
#   WHEELS=/path/to/wheels bash benchmarks/gpu_check.sh
#
# Every step runs under what is left of BUDGET seconds (default 290); logs go to
# ${OUT:-/tmp}/gpu_check/. Exit status: that of the first failing step.
set -euo pipefail
cd "$(dirname "$0")/.."
START=$SECONDS
BUDGET="${BUDGET:-290}"
PY="${PYTHON:-python3}"
if [ -z "${PYTHON:-}" ] && [ -x .venv/bin/python ] && .venv/bin/python -c 'import torch,sys; sys.exit(not torch.cuda.is_available())' 2>/dev/null; then
  PY=.venv/bin/python
fi
LOGS="${OUT:-/tmp}/gpu_check"
mkdir -p "$LOGS"
export PYTHONUNBUFFERED=1

step() { echo "== [$((SECONDS - START)) s] $*"; }
left() {
  local s=$((BUDGET - (SECONDS - START)))
  if [ "$s" -lt 10 ]; then echo "gpu_check: out of time (BUDGET=$BUDGET s)" >&2; exit 124; fi
  echo "$s"
}

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
TORCH="$("$PY" -c 'import torch, sys
if not torch.cuda.is_available():
    sys.exit("gpu_check: PyTorch sees no CUDA device")
print(torch.__version__.split("+")[0])')"
ARCH="$("$PY" -c 'import torch; print("%d.%d" % torch.cuda.get_device_capability())')"
step "python $("$PY" -c 'import sys; print(sys.version.split()[0])'), torch $TORCH, GPU architecture $ARCH"

# ---- 1. dependencies: avatarkit's (from pyproject.toml), gsplat, pytest; torch pinned
MISSING="$("$PY" - <<'PY'
import importlib.util, re, sys
try:
    import tomllib
except ImportError:  # Python < 3.11
    import tomli as tomllib
deps = tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"] + ["gsplat>=1.4", "pytest>=8"]
# Import names that differ from the distribution names.
modules = {"hydra-core": "hydra", "opencv-contrib-python-headless": "cv2", "scikit-image": "skimage",
           "openexr": "OpenEXR", "pyyaml": "yaml"}
missing = []
for dep in deps:
    name = re.split(r"[<>=!~ ;\[]", dep, maxsplit=1)[0]
    if name == "torch":
        continue
    if importlib.util.find_spec(modules.get(name.lower(), name.replace("-", "_"))) is None:
        missing.append(dep)
print(" ".join(missing))
PY
)"
if [ -n "$MISSING" ]; then
  step "installing: $MISSING (torch==$TORCH kept)"
  PIP_ARGS=(install -q --disable-pip-version-check)
  if [ -n "${WHEELS:-}" ]; then PIP_ARGS+=(--no-index --find-links "$WHEELS"); fi
  # shellcheck disable=SC2086  # one argument per requirement
  timeout "$(left)" "$PY" -m pip "${PIP_ARGS[@]}" $MISSING "torch==$TORCH" 2>&1 | tee "$LOGS/pip.log" | tail -n 20
else
  step "every dependency is installed"
fi

# ---- 2. gsplat's CUDA extension, built once for this architecture (cached by torch)
step "loading gsplat's CUDA extension (first use compiles it: a few minutes on 16 cores)"
export TORCH_CUDA_ARCH_LIST="${TORCH_CUDA_ARCH_LIST:-$ARCH}"
export MAX_JOBS="${MAX_JOBS:-$(nproc)}"
timeout "$(left)" "$PY" - <<'PY' 2>&1 | tee "$LOGS/gsplat_build.log" | tail -n 20
import time
import gsplat
t0 = time.time()
from gsplat.cuda._backend import _C  # prebuilt, or JIT-compiled here
if _C is None:
    raise SystemExit("gpu_check: gsplat found no CUDA toolkit (nvcc) to build its kernels")
print(f"gsplat {gsplat.__version__}: CUDA extension ready in {time.time() - t0:.0f} s")
PY

# ---- 3. parity tests on the GPU
step "parity tests: gsplat vs the torch backend on the GPU"
timeout "$(left)" "$PY" -m pytest -q -rs -p no:cacheprovider tests/rasterizers/test_rasterizer_gsplat.py \
  "tests/rasterizers/test_rasterizer_registry.py::test_contract[gsplat]" \
  tests/rasterizers/test_rasterizer_registry.py::test_builtin_backends_are_registered 2>&1 | tee "$LOGS/pytest.log"

# ---- 4. GPU timings
step "GPU timings (forward and forward+backward, fastest call)"
timeout "$(left)" "$PY" benchmarks/bench_rasterizer.py --device cuda --backends gsplat torch --repeats 10 --no-write \
  2>&1 | tee "$LOGS/bench.log"
step "done"
