"""A tiny trained avatar shared by the export tests (trained once per session)."""

from __future__ import annotations

import pytest

from builders import METHOD_FAST
from tiny_avatars import train_tiny


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """gaussianavatars on the procedural head: face-bound Gaussians, SH degree 3."""
    return train_tiny(tmp_path_factory.mktemp("tiny_head") / "run")


@pytest.fixture(scope="session")
def tiny_gart(tmp_path_factory):
    """GART on the procedural body: covariances from a non-orthonormal LBS blend, SH in frames."""
    # GART's one opacity reset (step 2002 of 3000) lands inside a 4-step run and its 0.05
    # prune then leaves a near-empty avatar; the export tests need a visible one.
    return train_tiny(tmp_path_factory.mktemp("tiny_gart") / "run", method="gart", steps=4,
                      extra=("schedule.opacity_reset_at=[]",))


@pytest.fixture(scope="session")
def tiny_body(request, tmp_path_factory):
    """A tiny trained run of a body method by name (gart is ``tiny_gart``), each trained once."""
    runs = {}

    def get(method: str):
        if method == "gart":
            return request.getfixturevalue("tiny_gart")
        if method not in runs:
            runs[method] = train_tiny(tmp_path_factory.mktemp(f"tiny_{method}") / "run", method=method,
                                      extra=tuple(METHOD_FAST.get(method, [])))  # fmt: skip
        return runs[method]

    return get
