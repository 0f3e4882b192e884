"""Checkpoints written atomically and read without executing code or trusting their sizes."""

from __future__ import annotations

import hashlib
import io
import re
from pathlib import Path
from typing import Any

import torch

from avatarkit.atomic import replacing
from avatarkit.digest import file_digest
from avatarkit.avatar import run_config
from avatarkit.devices import to_host
from avatarkit.errors import AvatarkitError
from avatarkit.safe_io.files import require_file
from avatarkit.safe_io.stored_tensors import check_gaussians, check_tensors, load_failure

#: What :func:`load` reads; the trainer writes it into every checkpoint.
FORMAT = "avatarkit-checkpoint-1"
#: ``step-<digits>.pt``: what :func:`latest` considers; other names in the folder are ignored.
NAME = re.compile(r"step-(\d+)\.pt")


def save(path: Path, state: dict[str, Any]) -> None:
    """Writes ``state`` to ``path`` through a temporary file, fsync and rename.

    A crash at any moment leaves either the previous file or the new one, never a torn one.
    """
    with replacing(Path(path), fsync=True) as tmp, open(tmp, "wb") as f:
        torch.save(to_host(state), f)  # device-free; a file object keeps the OSError of a full disk


def load(path: Path) -> dict[str, Any]:
    """Reads a checkpoint with ``weights_only=True``: tensors and plain data only.

    Every tensor must fit its stored bytes (no zero-stride giants), the Gaussians must
    agree on their count and SH size, and the trained values (Gaussians, deformer) must
    be finite. The state gains ``loaded_from``: the file and the SHA-256 of the bytes read.
    """
    path = require_file(path, "checkpoint")
    data = path.read_bytes()
    try:
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch reports refused globals and torn files alike
        raise AvatarkitError(f"{path}: not a loadable avatarkit checkpoint ({load_failure(exc)})") from exc
    if not isinstance(state, dict):
        raise AvatarkitError(f"{path}: a checkpoint holds a dict of training state, found {type(state).__name__}")
    if state.get("format", FORMAT) != FORMAT:
        raise AvatarkitError(f"{path}: checkpoint format {state['format']!r}, this avatarkit reads {FORMAT!r} "
                             "(written by another version of avatarkit?)")  # fmt: skip
    if not isinstance(state.get("fitted", True), bool):
        raise AvatarkitError(f"{path}: 'fitted' must be true or false, found {state['fitted']!r}")
    check_tensors(state, str(path), finite=False)
    if "gaussians" in state:
        sh_degree = state.get("sh_degree", 3)
        if isinstance(sh_degree, bool) or not isinstance(sh_degree, int) or not 0 <= sh_degree <= 4:
            raise AvatarkitError(f"{path}: 'sh_degree' must be an integer 0..4, found {sh_degree!r}")
        check_gaussians(state["gaussians"], sh_degree, str(path), _max_gaussians(path))
        check_tensors({"gaussians": state["gaussians"], "deformer": state.get("deformer", {}),
                       "refinement": state.get("refinement", {})}, str(path))  # fmt: skip
    state["loaded_from"] = {"file": str(path), "sha256": hashlib.sha256(data).hexdigest()}
    return state


def _max_gaussians(path: Path) -> int:
    """The cap ``densifier.max_gaussians`` of the run the checkpoint belongs to (0: none or unknown)."""
    run_dir = path.parent.parent
    if path.parent.name != "checkpoints" or not (run_dir / "config.yaml").is_file():
        return 0
    try:
        cap = (run_config.read(run_dir).get("densifier") or {}).get("max_gaussians", 0)
    except (AvatarkitError, AttributeError):
        return 0  # the config's own problems are reported where the config is used
    return cap if isinstance(cap, int) and not isinstance(cap, bool) and cap > 0 else 0


def sha256(path: Path) -> str:
    """SHA-256 of a checkpoint file's bytes."""
    return file_digest(path)


def step_of(path: Path) -> int:
    """The step a checkpoint's name gives (``step-0000300.pt`` -> 300)."""
    match = NAME.fullmatch(Path(path).name)
    if match is None:
        raise AvatarkitError(f"{path}: not a checkpoint name (expected step-<number>.pt)")
    return int(match.group(1))


def latest(run_dir: Path) -> Path:
    """The newest checkpoint of a run, by the step in its name."""
    ckpts = [p for p in (Path(run_dir) / "checkpoints").glob("step-*.pt") if NAME.fullmatch(p.name)]
    if not ckpts:
        raise AvatarkitError(f"{run_dir}: no checkpoints under checkpoints/ (expected step-<number>.pt)")
    return max(ckpts, key=step_of)
