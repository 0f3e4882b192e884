"""Checkpoints written atomically and read without executing code."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from avatarkit.errors import AvatarkitError


def save(path: Path, state: dict[str, Any]) -> None:
    """Writes ``state`` to ``path`` through a temporary file, fsync and rename.

    A crash at any moment leaves either the previous file or the new one, never a torn one.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def load(path: Path) -> dict[str, Any]:
    """Reads a checkpoint with ``weights_only=True``: tensors and plain data only."""
    if not path.is_file():
        raise AvatarkitError(f"{path}: checkpoint not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch reports refused globals and torn files alike
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise AvatarkitError(f"{path}: not a loadable avatarkit checkpoint ({first})") from exc
    if not isinstance(state, dict):
        raise AvatarkitError(f"{path}: a checkpoint holds a dict of training state, found {type(state).__name__}")
    return state


def latest(run_dir: Path) -> Path:
    """The newest checkpoint of a run."""
    ckpts = sorted((run_dir / "checkpoints").glob("step-*.pt"))
    if not ckpts:
        raise AvatarkitError(f"{run_dir}: no checkpoints under checkpoints/ (expected step-*.pt)")
    return ckpts[-1]
