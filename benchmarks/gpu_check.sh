#!/usr/bin/env bash
# GPU check of the whole pipeline in one go, on one CUDA machine, within BUDGET seconds
# (default 470: eight minutes less a margin, on one H100):
#   1. installs what is missing (avatarkit's dependencies, anny, gsplat, pytest) with torch
#      pinned to the build already installed, so pip never swaps the machine's CUDA torch for
#      another; an offline machine points WHEELS at a folder of wheels instead;
#   2. builds gsplat's CUDA extension for this GPU's architecture only (gsplat from PyPI
#      compiles its kernels on first use; a prebuilt wheel skips this step), while tiny CPU
#      runs of gaussianavatars and gart fill the caches that every later step reads (Anny's
#      data, the FLAME and SMPL files, the synthetic subjects, the cpu kernels: minutes on a
#      fresh machine, nothing on a warm one);
#   3. a few gsplat-vs-torch parity tests and the registry contract on the GPU;
#   4. one training step's loss on CUDA (torch and gsplat backends) against the CPU's
#      (benchmarks/gpu_step_parity.py, tolerance 1e-3 relative);
#   5. rasterizer timings on the GPU (benchmarks/bench_rasterizer.py), and gsplat's frames
#      per second at 1920×1080 with 100k Gaussians (forward only);
#   6. the four methods' default synthetic runs trained (device=cuda rasterizer=gsplat) and
#      evaluated on the GPU, cheapest first, each at its full default length while the
#      budget lasts; a method the budget does not reach is "not run: out of budget";
#   7. $LOGS/pipeline.md (benchmarks/gpu_pipeline_report.py: steps, steps/s, training wall,
#      peak GPU memory, novel-view and novel-pose PSNR per method) and $LOGS/summary.md,
#      everything measured, to paste into docs/benchmarks.md.
#
#   bash benchmarks/gpu_check.sh                 # PYTHON=python3 by default
#   WHEELS=/path/to/wheels bash benchmarks/gpu_check.sh
#
# Budget: steps 1-2 take what they need; then each check has a cap (PARITY_TESTS_S,
# STEP_PARITY_S, TIMINGS_S, FPS_S), the trainings share what is left, and REPORT_S is
# kept for the report. Logs go to ${OUT:-/tmp}/gpu_check/. Exit status: 3 when PyTorch
# sees no CUDA device (before anything is installed or written); that of a failed install
# or build; else that of the first failed check or run (124: a check the budget did not
# reach). A method that the budget did not reach or let finish is no failure.
set -euo pipefail
HERE=$PWD  # a relative OUT is taken from where the script was started
cd "$(dirname "$0")/.."
START=$SECONDS
BUDGET="${BUDGET:-470}"
PARITY_TESTS_S=45  # six small scenes and pytest's start
STEP_PARITY_S=90   # six tiny trainers (caches warm), one step each
TIMINGS_S=60       # four sizes × two backends, forward and forward+backward
FPS_S=30           # one 1080p scene, forward only
EVAL_S=45          # kept for a method's evaluation when its training starts
TRAIN_MIN_S=60     # a training is not started with less than this for it
REPORT_S=20        # kept for the end: the report, and the grace of a step killed at its limit
METHODS=(gaussianavatars gart gauhuman hugs)  # cheapest first
PY="${PYTHON:-python3}"
if [ -z "${PYTHON:-}" ] && [ -x .venv/bin/python ] && .venv/bin/python -c 'import torch,sys; sys.exit(not torch.cuda.is_available())' 2>/dev/null; then
  PY=.venv/bin/python
fi
export PYTHONUNBUFFERED=1

# ---- 0. a CUDA device, or one line and exit 3, before anything is written
TORCH="$("$PY" -c 'import sys, warnings
try:
    import torch
except ImportError as exc:
    sys.exit(f"gpu_check: {sys.executable} cannot import torch ({exc})")
with warnings.catch_warnings():  # a CUDA build without a driver warns here
    warnings.simplefilter("ignore")
    if not torch.cuda.is_available():
        print(f"gpu_check: no CUDA device is visible to PyTorch (torch {torch.__version__}); run this on a CUDA machine",
              file=sys.stderr)
        sys.exit(3)
print(torch.__version__.split("+")[0])')" || exit $?
LOGS="${OUT:-/tmp}/gpu_check"
case $LOGS in /*) ;; *) LOGS="$HERE/$LOGS" ;; esac
mkdir -p "$LOGS"
: > "$LOGS/steps.tsv"
RC=0

step() { echo "== [$((SECONDS - START)) s] $*"; }
# Seconds a step may run: what is left of BUDGET less $2 (kept for later steps), at most $1 (0: no cap).
left() {
  local s=$((BUDGET - (SECONDS - START) - ${2:-0}))
  if [ "${1:-0}" -gt 0 ] && [ "$s" -gt "$1" ]; then s=$1; fi
  echo "$s"
}
record() { printf '%s\t%s\t%s\n' "$1" "$2" "$3" >> "$LOGS/steps.tsv"; }
fail() { if [ "$RC" -eq 0 ]; then RC=$1; fi; }
# The last lines of a log, progress bars' carriage returns made line breaks.
show_tail() { tr '\r' '\n' < "$1" | grep -v '^[[:space:]]*$' | tail -n "${2:-12}" || true; }

# run_step NAME CAP KEEP CMD...: CMD under `left CAP KEEP` seconds (not started under 10),
# its output in $LOGS/NAME.log and its tail on the console, its outcome in steps.tsv.
# Returns CMD's status (124: stopped at its limit, or not started).
run_step() {
  local name=$1 s rc=0 t0=$SECONDS outcome=ok
  s=$(left "$2" "$3")
  shift 3
  if [ "$s" -lt 10 ]; then
    step "$name: not run: out of budget"
    record "$name" "not run: out of budget" 0
    return 124
  fi
  step "$name (at most $s s)"
  timeout -k 10 "$s" "$@" > "$LOGS/$name.log" 2>&1 || rc=$?
  show_tail "$LOGS/$name.log"
  case $rc in
    0) ;;
    124 | 137) outcome="stopped at its limit ($s s)" ;;
    *) outcome="failed (exit $rc)" ;;
  esac
  record "$name" "$outcome" $((SECONDS - t0))
  return "$rc"
}

GPU="$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null | head -n 1 || true)"
ARCH="$("$PY" -c 'import torch; print("%d.%d" % torch.cuda.get_device_capability())')"
GPU="${GPU:-$("$PY" -c 'import torch; print(torch.cuda.get_device_name())')}"
step "$GPU; python $("$PY" -c 'import sys; print(sys.version.split()[0])'), torch $TORCH, GPU architecture $ARCH"

# ---- 1. dependencies: avatarkit's (from pyproject.toml), anny, gsplat, pytest; torch pinned
MISSING="$("$PY" - <<'PY'
import importlib.util, re, sys
try:
    import tomllib
except ImportError:  # Python < 3.11
    import tomli as tomllib
deps = tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"] + ["anny>=0.6", "gsplat>=1.4", "pytest>=8"]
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
  PIP_ARGS=(install -q --disable-pip-version-check)
  if [ -n "${WHEELS:-}" ]; then PIP_ARGS+=(--no-index --find-links "$WHEELS"); fi
  step "installing: $MISSING (torch==$TORCH kept)"
  # shellcheck disable=SC2086  # one argument per requirement
  run_step pip 0 "$REPORT_S" "$PY" -m pip "${PIP_ARGS[@]}" $MISSING "torch==$TORCH" || exit $?
else
  step "every dependency is installed"
fi

# ---- 2. gsplat's CUDA extension, built once for this architecture (cached by torch), while
# the caches fill: one tiny CPU run per body model, one after the other (Anny's cache is shared)
step "filling avatarkit's caches in the background ($LOGS/warmup.log)"
# shellcheck disable=SC2016  # expanded by the bash that runs it, with $0 = python, $1 = the folder
WARMUP='for m in gaussianavatars gart; do
  "$0" -m avatarkit train "method=$m" debug=tiny device=cpu rasterizer=torch "hydra.run.dir=$1/$m" || exit
done'
rm -rf "$LOGS/warmup"
WARM_T0=$SECONDS
timeout -k 10 "$(left 0 "$REPORT_S")" bash -c "$WARMUP" "$PY" "$LOGS/warmup" > "$LOGS/warmup.log" 2>&1 &
WARM=$!
trap 'if [ -n "$WARM" ]; then kill "$WARM" 2>/dev/null || true; fi' EXIT  # timeout passes it on to the runs
export TORCH_CUDA_ARCH_LIST="${TORCH_CUDA_ARCH_LIST:-$ARCH}"
export MAX_JOBS="${MAX_JOBS:-$(nproc)}"
run_step gsplat_build 0 "$REPORT_S" "$PY" - <<'PY' || exit $?
import time
import gsplat
t0 = time.time()
from gsplat.cuda._backend import _C  # prebuilt, or JIT-compiled here
if _C is None:
    raise SystemExit("gpu_check: gsplat found no CUDA toolkit (nvcc) to build its kernels")
print(f"gsplat {gsplat.__version__}: CUDA extension ready in {time.time() - t0:.0f} s")
PY
step "waiting for the caches"
WARM_RC=0
wait "$WARM" || WARM_RC=$?
WARM=""
show_tail "$LOGS/warmup.log" 4
case $WARM_RC in
  0) record warmup ok $((SECONDS - WARM_T0)) ;;
  *) record warmup "failed (exit $WARM_RC)" $((SECONDS - WARM_T0)); fail "$WARM_RC" ;;
esac

# ---- 3. parity tests on the GPU: one scene per compositing mode, SH and covariances, gradients
run_step parity_tests "$PARITY_TESTS_S" "$REPORT_S" "$PY" -m pytest -q -x -rs -p no:cacheprovider \
  "tests/rasterizers/test_rasterizer_gsplat.py::test_images_match_torch[classic-RGB+ED]" \
  "tests/rasterizers/test_rasterizer_gsplat.py::test_images_match_torch[antialiased-RGB+ED]" \
  "tests/rasterizers/test_rasterizer_gsplat.py::test_edge_cases_sh_and_covariances_match_torch[3]" \
  tests/rasterizers/test_rasterizer_gsplat.py::test_gradients_match_torch \
  "tests/rasterizers/test_rasterizer_registry.py::test_contract[gsplat]" \
  tests/rasterizers/test_rasterizer_registry.py::test_builtin_backends_are_registered || fail $?

# ---- 4. one training step on CUDA against the CPU's
run_step step_parity "$STEP_PARITY_S" "$REPORT_S" "$PY" benchmarks/gpu_step_parity.py --out "$LOGS/step_parity.md" || fail $?

# ---- 5. GPU timings: four sizes, then gsplat's frames per second at 1080p
run_step rasterizer_timings "$TIMINGS_S" "$REPORT_S" "$PY" benchmarks/bench_rasterizer.py --device cuda \
  --backends gsplat torch --repeats 10 --no-write || fail $?
run_step render_1080p "$FPS_S" "$REPORT_S" "$PY" benchmarks/bench_rasterizer.py --device cuda --backends gsplat \
  --forward-only --sizes 100000x1080 --width 1920 --repeats 20 || fail $?

# ---- 6. the methods' default runs, trained and evaluated on the GPU while the budget lasts
# train_and_eval METHOD: writes $LOGS/runs/METHOD.status, the outcome the report shows.
train_and_eval() {
  local m=$1 dir="$LOGS/runs/$1" rc=0
  if [ "$(left 0 $((REPORT_S + EVAL_S)))" -lt "$TRAIN_MIN_S" ]; then
    step "$m: not run: out of budget"
    record "train_$m" "not run: out of budget" 0
    echo "not run: out of budget" > "$dir.status"
    return 0
  fi
  run_step "train_$m" 0 $((REPORT_S + EVAL_S)) "$PY" -m avatarkit train "method=$m" device=cuda rasterizer=gsplat \
    train.preview_every=0 "hydra.run.dir=$dir" || rc=$?
  case $rc in
    0) ;;
    124 | 137) echo "not finished: out of budget" > "$dir.status"; return 0 ;;
    *) echo "training failed (exit $rc)" > "$dir.status"; fail "$rc"; return 0 ;;
  esac
  run_step "eval_$m" 0 "$REPORT_S" "$PY" -m avatarkit eval "run=$dir" device=cuda || rc=$?
  case $rc in
    0) echo ok > "$dir.status" ;;
    124 | 137) echo "evaluation not finished: out of budget" > "$dir.status" ;;
    *) echo "evaluation failed (exit $rc)" > "$dir.status"; fail "$rc" ;;
  esac
}
rm -rf "$LOGS/runs"
mkdir -p "$LOGS/runs"
for m in "${METHODS[@]}"; do train_and_eval "$m"; done

# ---- 7. the report
step "report: $LOGS/pipeline.md and $LOGS/summary.md"
"$PY" benchmarks/gpu_pipeline_report.py "$LOGS/runs" "$LOGS/pipeline.md" --methods "${METHODS[@]}" > /dev/null || fail $?

# section TITLE FILE: a Markdown section holding FILE's text, or a line saying it was not measured.
section() {
  printf '\n### %s\n\n' "$1"
  if [ -s "$2" ]; then cat "$2"; else echo "Not measured (see steps above)."; fi
}
summary() {
  local gsplat
  gsplat="$(grep -o 'gsplat [0-9][^:]*' "$LOGS/gsplat_build.log" 2>/dev/null | head -n 1 || true)"
  echo "## GPU check"
  echo
  echo "\`bash benchmarks/gpu_check.sh\` ($(date -u +%Y-%m-%d), commit $(git rev-parse --short HEAD 2>/dev/null || echo unknown)):" \
    "$GPU, $(nproc) CPU cores, torch $TORCH, ${gsplat:-gsplat not loaded}, architecture $ARCH;" \
    "$((SECONDS - START)) s of a $BUDGET s budget."
  echo
  echo "| step | outcome | seconds |"
  echo "|---|---|---|"
  awk -F '\t' '{ printf "| %s | %s | %s |\n", $1, $2, $3 }' "$LOGS/steps.tsv"
  if [ -f "$LOGS/parity_tests.log" ]; then show_tail "$LOGS/parity_tests.log" 1 > "$LOGS/parity_tests.md"; fi
  section "gsplat vs torch parity tests (pytest)" "$LOGS/parity_tests.md"
  section "One training step, CUDA against the CPU" "$LOGS/step_parity.md"
  grep '^|' "$LOGS/rasterizer_timings.log" 2>/dev/null > "$LOGS/rasterizer_timings.md" || true
  section "Rasterizer on the GPU (bench_rasterizer.py --device cuda --backends gsplat torch; ms, fastest (median))" \
    "$LOGS/rasterizer_timings.md"
  grep -m 1 'gsplat:.*FPS' "$LOGS/render_1080p.log" 2>/dev/null > "$LOGS/render_1080p.md" || true
  section "gsplat at 1920×1080, 100k Gaussians, forward only (FPS = 1 / fastest call)" "$LOGS/render_1080p.md"
  section "Default synthetic runs on the GPU (device=cuda rasterizer=gsplat; PSNR under the nerfbaselines protocol, val = novel view, test = novel pose)" \
    "$LOGS/pipeline.md"
}
summary > "$LOGS/summary.md"
cat "$LOGS/summary.md"
step "done (exit $RC)"
exit "$RC"
