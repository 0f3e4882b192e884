"""Shared fixtures: keep every cache and run inside the test session's temporary folders."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Caches that are slow to build (numba kernels, Anny, subjects) are shared with the user's
# cache on purpose: CI and fresh clones reuse them. Runs go to per-test folders.


@pytest.fixture
def run_root(tmp_path: Path) -> Path:
    out = tmp_path / "outputs"
    out.mkdir()
    return out


def pytest_configure(config):
    os.environ.setdefault("TORCH_EXTENSIONS_DIR", str(Path.home() / ".cache" / "avatarkit" / "torch_extensions"))
