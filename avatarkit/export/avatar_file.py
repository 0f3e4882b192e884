"""The avatarkit avatar file: a trained avatar, lossless, in one file that loads without code.

The file is a ``torch.save`` archive of plain tensors, strings and numbers, read back with
``torch.load(weights_only=True)`` (no pickled objects, nothing runs). It holds:

- ``config``: the run config as YAML text (body model, deformer, rasterizer, render
  settings, the dataset it was trained on);
- ``gaussians``: the canonical Gaussian set, trainable ``params`` and per-Gaussian
  ``attrs`` (the deformer's binding: parent faces, skinning weights, ...);
- ``deformer``: the deformer's ``state_dict`` (its networks and any trainable body parts);
- ``body_model``: the model file the avatar was trained with, by path and SHA-256 (model
  files are licensed, so they are named, not copied);
- ``body_params``: the subject's body parameters (smplx names) for every timestep of
  every split, and ``cameras``: every split's cameras, so the avatar renders and plays its
  sequences without the dataset.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from avatarkit.errors import AvatarkitError

FORMAT = "avatarkit-avatar-1"
#: Keys every avatar file holds, and the types they must have.
REQUIRED = {
    "format": str,
    "config": str,
    "step": int,
    "sh_degree": int,
    "gaussians": dict,
    "deformer": dict,
    "body_model": dict,
    "background": list,
    "timesteps": torch.Tensor,
    "body_params": dict,
    "cameras": dict,
}


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def pack_params(params: dict[int, dict[str, np.ndarray]]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Per-timestep body parameters as one [T, D] tensor per name.

    Args:
        params: unbatched arrays by name, per timestep.

    Returns:
        The sorted timesteps [T] and the stacked parameters by name.
    """
    timesteps = sorted(params)
    names = sorted(params[timesteps[0]]) if timesteps else []
    for t in timesteps:
        if sorted(params[t]) != names:
            raise AvatarkitError(f"timestep {t} has body parameters {sorted(params[t])}, timestep {timesteps[0]} {names}")
    stacked = {k: torch.as_tensor(np.stack([np.asarray(params[t][k]).reshape(-1) for t in timesteps])) for k in names}
    return torch.tensor(timesteps, dtype=torch.long), stacked


def pack_cameras(frames: list[Any]) -> dict[str, torch.Tensor]:
    """A split's frames as tensors: K [C,3,3], w2c [C,4,4], size [C,2] (w, h), timestep, camera [C]."""
    return {
        "K": torch.as_tensor(np.stack([f.K for f in frames]) if frames else np.zeros((0, 3, 3)), dtype=torch.float64),
        "w2c": torch.as_tensor(np.stack([f.w2c for f in frames]) if frames else np.zeros((0, 4, 4)), dtype=torch.float64),
        "size": torch.tensor([[f.width, f.height] for f in frames], dtype=torch.long).reshape(-1, 2),
        "timestep": torch.tensor([f.timestep for f in frames], dtype=torch.long),
        "camera": torch.tensor([f.camera for f in frames], dtype=torch.long),
    }


def write(path: Path, state: dict[str, Any]) -> None:
    """Writes an avatar file atomically (temporary file, fsync, rename)."""
    missing = sorted(set(REQUIRED) - set(state))
    assert not missing, missing
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would hide the file from other users
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read(path: Path) -> dict[str, Any]:
    """Reads and checks an avatar file; tensors and plain data only (``weights_only=True``)."""
    path = Path(path)
    if not path.is_file():
        raise AvatarkitError(f"{path}: avatar file not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # refused globals, torn archives and foreign files alike
        raise AvatarkitError(f"{path}: not a loadable avatarkit avatar file ({_reason(exc)})") from exc
    if not isinstance(state, dict):
        raise AvatarkitError(f"{path}: an avatar file holds a dict, found {type(state).__name__}")
    if state.get("format") != FORMAT:
        raise AvatarkitError(f"{path}: 'format' must be '{FORMAT}', found {state.get('format')!r}")
    for key, kind in REQUIRED.items():
        if not isinstance(state.get(key), kind):
            raise AvatarkitError(f"{path}: '{key}' must be a {kind.__name__}, found {type(state.get(key)).__name__}")
    gaussians = state["gaussians"]
    for key in ("params", "attrs"):
        group = gaussians.get(key)
        if not isinstance(group, dict) or not all(isinstance(v, torch.Tensor) for v in group.values()):
            raise AvatarkitError(f"{path}: 'gaussians.{key}' must map names to tensors")
    sizes = {k: v.shape[0] if v.dim() else None for k, v in [*gaussians["params"].items(), *gaussians["attrs"].items()]}
    if not gaussians["params"] or len(set(sizes.values())) != 1:
        raise AvatarkitError(f"{path}: per-Gaussian tensors must share their first dimension, found {sizes}")
    T = state["timesteps"].shape[0]
    for name, value in state["body_params"].items():
        if not isinstance(value, torch.Tensor) or value.dim() != 2 or value.shape[0] != T:
            raise AvatarkitError(f"{path}: body_params '{name}' must be a [{T}, D] tensor")
        if not bool(torch.isfinite(value).all()):
            raise AvatarkitError(f"{path}: body_params '{name}' has NaN/Inf values")
    for split, cams in state["cameras"].items():
        if not isinstance(cams, dict) or set(cams) != {"K", "w2c", "size", "timestep", "camera"}:
            raise AvatarkitError(f"{path}: cameras '{split}' must hold K, w2c, size, timestep and camera")
    return state


def _reason(exc: Exception) -> str:
    """torch.load's refusal in one line, without its advice to load unsafely."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    if lines and lines[0].startswith("Weights only load failed"):
        at = next((i for i, line in enumerate(lines) if "WeightsUnpickler error" in line), len(lines) - 1)
        detail = lines[at + 1] if at + 1 < len(lines) else "refused"
        return f"not tensors and plain data only, or not a torch archive: {detail}"
    return lines[0] if lines else type(exc).__name__
