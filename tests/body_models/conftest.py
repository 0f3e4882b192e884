"""Model files shared by the body-model tests, generated once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from avatarkit.body_models.files import write_flame, write_smpl


@pytest.fixture(scope="session")
def model_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("body_models")


@pytest.fixture(scope="session")
def flame_files(model_dir: Path) -> dict[str, Path]:
    """Procedural FLAME files in both formats (the same arrays)."""
    return {fmt: write_flame(model_dir / f"flame.{fmt}", fmt=fmt) for fmt in ("pkl", "npz")}


@pytest.fixture(scope="session")
def smpl_files(model_dir: Path) -> dict[str, Path]:
    """Procedural SMPL files in both formats (the same arrays)."""
    return {fmt: write_smpl(model_dir / f"smpl.{fmt}", fmt=fmt, num_betas=10) for fmt in ("pkl", "npz")}
