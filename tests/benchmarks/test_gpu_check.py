"""gpu_check.sh and gpu_step_parity.py on a machine without a GPU: valid shell, and a clean refusal.

Both run with ``CUDA_VISIBLE_DEVICES=""``, so PyTorch sees no device even where there is one.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "gpu_check.sh"


def no_gpu_env(tmp_path: Path) -> dict[str, str]:
    """The environment of a run without CUDA, with home and temporary folders of its own to watch."""
    for name in ("home", "tmp", "out"):
        (tmp_path / name).mkdir()
    return dict(os.environ, CUDA_VISIBLE_DEVICES="", PYTHON=sys.executable, OUT=str(tmp_path / "out"),
                HOME=str(tmp_path / "home"), TMPDIR=str(tmp_path / "tmp"), XDG_CACHE_HOME=str(tmp_path / "home" / ".cache"))  # fmt: skip


def lines(proc: subprocess.CompletedProcess) -> list[str]:
    return [line for line in (proc.stdout + proc.stderr).splitlines() if line.strip()]


def test_script_is_valid_bash():
    subprocess.run(["bash", "-n", str(SCRIPT)], check=True)


def test_shellcheck_finds_no_warnings():
    if shutil.which("shellcheck") is None:
        pytest.skip("shellcheck is not installed (apt-get install shellcheck)")
    proc = subprocess.run(["shellcheck", "--severity=warning", str(SCRIPT)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout


def test_without_a_gpu_it_refuses_in_one_line_and_writes_nothing(tmp_path):
    env = no_gpu_env(tmp_path)
    start = time.monotonic()
    proc = subprocess.run(["bash", str(SCRIPT)], env=env, capture_output=True, text=True, timeout=60)
    assert time.monotonic() - start < 30
    assert proc.returncode == 3, proc.stdout + proc.stderr
    out = lines(proc)
    assert len(out) == 1 and out[0].startswith("gpu_check: no CUDA device is visible"), out
    for name in ("out", "home", "tmp"):  # not even the log folder: the check comes first
        assert not any((tmp_path / name).iterdir()), name


def test_step_parity_refuses_without_cuda(tmp_path):
    env = no_gpu_env(tmp_path)
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_step_parity.py")], env=env,
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 2, proc.stdout + proc.stderr
    out = lines(proc)
    assert len(out) == 1 and out[0].startswith("gpu_step_parity: no CUDA device is visible"), out
