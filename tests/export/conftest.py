"""A tiny trained avatar shared by the export tests (trained once per session)."""

from __future__ import annotations

import pytest

from tiny_avatars import train_tiny


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """gaussianavatars on the procedural head: face-bound Gaussians, SH degree 3."""
    return train_tiny(tmp_path_factory.mktemp("tiny_head") / "run")


@pytest.fixture(scope="session")
def tiny_gart(tmp_path_factory):
    """GART on the procedural body: covariances from a non-orthonormal LBS blend, SH in frames."""
    return train_tiny(tmp_path_factory.mktemp("tiny_gart") / "run", method="gart", steps=4)
