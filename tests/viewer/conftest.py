"""A tiny trained avatar for the viewer tests; browser tests skip, saying why, without Chromium."""

from __future__ import annotations

import importlib.util
import os

import pytest

from avatarkit.engine.trainer import Trainer
from browser import CHROMIUM
from builders import FAST, compose_run


@pytest.fixture(scope="session")
def viewer_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("viewer") / "run"
    Trainer(compose_run(["method=gaussianavatars", *FAST, "train.iterations=4"]), run).fit()
    return run


@pytest.fixture
def chromium():
    """Skips unless Debian's chromium and Python Playwright are installed (tools/test.sh installs chromium as root)."""
    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"{CHROMIUM} not found: install Debian's 'chromium' package (tools/test.sh does so when run "
                    "as root with apt-get)")  # fmt: skip
    if importlib.util.find_spec("playwright") is None:
        pytest.skip("Python package 'playwright' not installed (pip install -e '.[dev]')")
    return CHROMIUM
