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

from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from avatarkit.atomic import replacing
from avatarkit.checks import check_intrinsics
from avatarkit.data.base import check_rotation
from avatarkit.digest import file_digest
from avatarkit.errors import AvatarkitError
from avatarkit.safe_io import yaml_text
from avatarkit.safe_io.files import require_file
from avatarkit.safe_io.stored_tensors import check_gaussians, check_tensors, load_failure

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
    """SHA-256 of a file's bytes (the model file an avatar was made with)."""
    return file_digest(path)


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
    # cpu: what the file holds (device-free)
    stacked = {k: torch.as_tensor(np.stack([np.asarray(params[t][k]).reshape(-1) for t in timesteps])) for k in names}  # cpu: file contents
    return torch.tensor(timesteps, dtype=torch.long), stacked  # cpu: file contents


def pack_cameras(frames: list[Any]) -> dict[str, torch.Tensor]:
    """A split's frames as tensors: K [C,3,3], w2c [C,4,4], size [C,2] (w, h), timestep, camera [C],
    on the CPU: what the file holds."""
    return {
        "K": torch.as_tensor(np.stack([f.K for f in frames]) if frames else np.zeros((0, 3, 3)), dtype=torch.float64),  # cpu: file contents
        "w2c": torch.as_tensor(np.stack([f.w2c for f in frames]) if frames else np.zeros((0, 4, 4)), dtype=torch.float64),  # cpu: file contents
        "size": torch.tensor([[f.width, f.height] for f in frames], dtype=torch.long).reshape(-1, 2),  # cpu: file contents
        "timestep": torch.tensor([f.timestep for f in frames], dtype=torch.long),  # cpu: file contents
        "camera": torch.tensor([f.camera for f in frames], dtype=torch.long),  # cpu: file contents
    }


def write(path: Path, state: dict[str, Any]) -> None:
    """Writes an avatar file atomically (temporary file, fsync, rename)."""
    missing = sorted(set(REQUIRED) - set(state))
    assert not missing, missing
    with replacing(Path(path), fsync=True) as tmp, open(tmp, "wb") as f:
        torch.save(state, f)  # a file object keeps the OSError of a full disk


#: Largest image side a stored camera may ask to render.
MAX_IMAGE_SIDE = 16384


def read(path: Path) -> dict[str, Any]:
    """Reads and checks an avatar file; tensors and plain data only (``weights_only=True``).

    Tensors must fit the bytes the file holds, the Gaussians must agree on their count,
    match the stored SH degree and stay within the run's ``densifier.max_gaussians``, and
    every float value must be finite.
    """
    path = require_file(path, "avatar file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # refused globals, torn archives and foreign files alike
        raise AvatarkitError(f"{path}: not a loadable avatarkit avatar file ({load_failure(exc)})") from exc
    if not isinstance(state, dict):
        raise AvatarkitError(f"{path}: an avatar file holds a dict, found {type(state).__name__}")
    if state.get("format") != FORMAT:
        newer = " (written by another version of avatarkit?)" if str(state.get("format")).startswith("avatarkit-avatar-") else ""
        raise AvatarkitError(f"{path}: 'format' must be '{FORMAT}', found {state.get('format')!r}{newer}")
    for key, kind in REQUIRED.items():
        if not isinstance(state.get(key), kind):
            article = "an" if kind.__name__[0] in "aeiou" else "a"
            raise AvatarkitError(f"{path}: '{key}' must be {article} {kind.__name__}, found {type(state.get(key)).__name__}")
    check_tensors(state, str(path))
    bg = state["background"]
    if len(bg) != 3 or not all(isinstance(c, float) and 0.0 <= c <= 1.0 for c in bg):
        raise AvatarkitError(f"{path}: 'background' must be 3 numbers in 0..1, found {bg!r:.80}")
    if not 0 <= state["sh_degree"] <= 4:
        raise AvatarkitError(f"{path}: 'sh_degree' must be 0..4, found {state['sh_degree']}")
    cap = _max_gaussians(state["config"], path)
    check_gaussians(state["gaussians"], state["sh_degree"], str(path), cap)
    T = state["timesteps"].shape[0]
    for name, value in state["body_params"].items():
        if not isinstance(value, torch.Tensor) or value.dim() != 2 or value.shape[0] != T:
            raise AvatarkitError(f"{path}: body_params '{name}' must be a [{T}, D] tensor")
    for split, cams in state["cameras"].items():
        _check_cameras(cams, f"{path}: cameras '{split}'")
    return state


def _max_gaussians(config: str, path: Path) -> int:
    """The cap the stored run config's densifier sets (0: none)."""
    try:
        cfg = yaml_text.load(config, f"{path}: 'config'")
    except yaml.YAMLError as exc:
        raise AvatarkitError(f"{path}: 'config' is not valid YAML ({exc.__class__.__name__})") from exc
    if not isinstance(cfg, dict) or not all(isinstance(cfg.get(k), dict) for k in ("body_model", "deformer")):
        raise AvatarkitError(f"{path}: 'config' must be a run config with 'body_model' and 'deformer' sections")
    cap = (cfg.get("densifier") or {}).get("max_gaussians", 0) if isinstance(cfg.get("densifier"), dict) else 0
    return cap if isinstance(cap, int) and not isinstance(cap, bool) and cap > 0 else 0


def _check_cameras(cams: Any, where: str) -> None:
    """A split's cameras: K [C, 3, 3], w2c [C, 4, 4], size [C, 2] within bounds, timestep and camera [C]."""
    shapes = {"K": (3, 3), "w2c": (4, 4), "size": (2,), "timestep": (), "camera": ()}
    if not isinstance(cams, dict) or set(cams) != set(shapes) or not all(isinstance(v, torch.Tensor) for v in cams.values()):
        raise AvatarkitError(f"{where} must hold K, w2c, size, timestep and camera tensors")
    C = cams["K"].shape[0] if cams["K"].dim() else -1
    for key, tail in shapes.items():
        if tuple(cams[key].shape) != (C, *tail):
            raise AvatarkitError(f"{where}: '{key}' is {list(cams[key].shape)}, expected [{C}{''.join(f', {d}' for d in tail)}]")
    for i, w2c in enumerate(cams["w2c"]):
        check_rotation(w2c[:3, :3].numpy(), f"{where} camera {i}", "w2c")
    if C and not (1 <= int(cams["size"].min()) and int(cams["size"].max()) <= MAX_IMAGE_SIDE):
        raise AvatarkitError(f"{where}: image sizes must lie in 1..{MAX_IMAGE_SIDE}, found "
                             f"{int(cams['size'].min())}..{int(cams['size'].max())}")  # fmt: skip
    for i, (K, (w, h)) in enumerate(zip(cams["K"], cams["size"].tolist())):
        check_intrinsics(K.numpy(), w, h, f"{where} camera {i}")
