"""The ``nersemble`` format: GaussianAvatars' preprocessed NeRSemble layout, read unchanged.

``transforms_{train,val,test}.json`` list frames with an OpenGL camera-to-world
``transform_matrix``; each frame names a per-timestep FLAME npz. Subjects with an
SMPL body use the same json with ``smpl_param_path`` instead (see docs/data.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from avatarkit.data.base import DATASETS, ROTATION_TOLERANCE, SPLITS, DatasetFormat, Frame, check_rotation, fov_to_focal
from avatarkit.data.images import image_size
from avatarkit.data.listed_paths import listed_path
from avatarkit.safe_io.npyfiles import load_npz
from avatarkit.errors import AvatarkitError
from avatarkit.safe_io import json_text

# Flips the y and z camera axes: OpenGL/Blender (y up, z back) <-> OpenCV (y down, z forward).
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])

_MODEL_SUFFIXES = (".npz", ".pkl")
#: Largest array a per-timestep parameter file may hold (a FLAME static offset is 60 KB).
PARAM_FILE_BYTES = 64 << 20


def opengl_c2w_to_opencv_w2c(c2w: np.ndarray) -> np.ndarray:
    """OpenCV world-to-camera transform of an OpenGL camera-to-world one.

    Args:
        c2w: OpenGL camera-to-world. [4, 4]

    Returns:
        OpenCV world-to-camera, float32. [4, 4]
    """
    return np.linalg.inv(np.asarray(c2w, np.float64) @ _GL_TO_CV).astype(np.float32)


def opencv_w2c_to_opengl_c2w(w2c: np.ndarray) -> np.ndarray:
    """Inverse of :func:`opengl_c2w_to_opencv_w2c`. [4, 4] -> [4, 4]"""
    return np.linalg.inv(np.asarray(w2c, np.float64)) @ _GL_TO_CV


def _get(frame: dict, top: dict, key: str) -> Any:
    """A per-frame value, falling back to the json's top level (None when neither has it)."""
    return frame[key] if key in frame else top.get(key)


def _number(value: Any, key: str, where: str, positive: bool = False, integer: bool = False) -> float:
    """A json number checked to be finite (and positive or whole where asked)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok and integer:
        ok = float(value).is_integer()
    if ok and positive:
        ok = value > 0
    if not ok:
        what = "a positive " if positive else "a finite "
        raise AvatarkitError(f"{where}: '{key}' must be {what}{'integer' if integer else 'number'}, got {value!r}")
    return int(value) if integer else float(value)


def _path_value(entry: dict, key: str, where: str) -> str:
    """A listed relative path: a non-empty string."""
    value = entry[key]
    if not isinstance(value, str) or not value:
        raise AvatarkitError(f"{where}: '{key}' must be a relative file path (a string), got {value!r}")
    return value


def _optional(frame: dict, top: dict, key: str, where: str, **checks: bool) -> float | None:
    value = _get(frame, top, key)
    return None if value is None else _number(value, key, where, **checks)


def _intrinsics(frame: dict, top: dict, w: int, h: int, where: str) -> np.ndarray:
    """K from ``fl_x, fl_y, cx, cy`` or from ``camera_angle_x`` (and optional ``_y``). [3, 3]"""
    fx = _optional(frame, top, "fl_x", where, positive=True)
    fy = _optional(frame, top, "fl_y", where, positive=True)
    if fx is None:
        angle_x = _optional(frame, top, "camera_angle_x", where, positive=True)
        if angle_x is None:
            raise AvatarkitError(f"{where}: frame has neither 'fl_x' nor 'camera_angle_x'")
        angle_y = _optional(frame, top, "camera_angle_y", where, positive=True)
        for key, angle in (("camera_angle_x", angle_x), ("camera_angle_y", angle_y)):
            if angle is not None and angle >= math.pi:
                raise AvatarkitError(f"{where}: '{key}' is {angle} rad; a field of view lies in (0, pi)")
        fx = fov_to_focal(angle_x, w)
        fy = fov_to_focal(angle_y, h) if angle_y is not None else fx
    fy = fx if fy is None else fy
    cx, cy = _optional(frame, top, "cx", where), _optional(frame, top, "cy", where)
    cx = w / 2.0 if cx is None else cx
    cy = h / 2.0 if cy is None else cy
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], np.float32)


def _camera_to_world(value: Any, where: str) -> np.ndarray:
    """``transform_matrix`` as an invertible, finite 4x4 array. [4, 4]"""
    try:
        c2w = np.asarray(value, np.float64)
    except (TypeError, ValueError) as exc:  # ragged rows, strings
        raise AvatarkitError(f"{where}: 'transform_matrix' must be 4 rows of 4 numbers ({exc})") from exc
    if c2w.shape != (4, 4):
        raise AvatarkitError(f"{where}: 'transform_matrix' has shape {c2w.shape}, expected 4x4")
    if not np.isfinite(c2w).all():
        raise AvatarkitError(f"{where}: 'transform_matrix' holds NaN/Inf values")
    check_rotation(c2w[:3, :3], where, "transform_matrix")
    if np.abs(c2w[3] - [0.0, 0.0, 0.0, 1.0]).max() > ROTATION_TOLERANCE:
        raise AvatarkitError(f"{where}: 'transform_matrix' last row is {c2w[3].tolist()}, expected [0, 0, 0, 1]")
    return c2w


def _resolve(path: Path) -> Path:
    """A listed image path; Blender-style paths may omit the ``.png``."""
    if not path.exists() and not path.suffix:
        return path.with_suffix(".png")
    return path


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise AvatarkitError(f"{path}: body parameter file missing")
    return load_npz(path, max_bytes=PARAM_FILE_BYTES)


def _vector(data: dict[str, np.ndarray], key: str, size: int | None, path: Path, default: bool) -> np.ndarray:
    """``data[key]`` flattened to float32, zeros of ``size`` when optional and absent."""
    if key not in data:
        if default and size is not None:
            return np.zeros(size, np.float32)
        raise AvatarkitError(f"{path}: key '{key}' missing; keys present: {sorted(data)}")
    raw = data[key]
    if raw.dtype.kind not in "fiu":
        raise AvatarkitError(f"{path}: '{key}' holds {raw.dtype} values, expected numbers")
    if raw.ndim > 2 or (raw.ndim == 2 and raw.shape[0] != 1):
        raise AvatarkitError(f"{path}: '{key}' has shape {list(raw.shape)}, expected [N] or [1, N]")
    value = raw.astype(np.float32).reshape(-1)
    if value.size == 0:
        raise AvatarkitError(f"{path}: '{key}' is empty")
    if size is not None and value.size != size:
        raise AvatarkitError(f"{path}: '{key}' has {value.size} values, expected {size}")
    return value


def flame_npz_to_smplx(data: dict[str, np.ndarray], path: Path, betas: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """GaussianAvatars FLAME keys to smplx argument names.

    Args:
        data: npz contents: ``translation rotation neck_pose jaw_pose`` (1, 3),
            ``eyes_pose`` (1, 6), ``shape`` (S), ``expr`` (1, E), optional ``static_offset``.
        path: the file, for messages.
        betas: shape to use when the file has no ``shape`` (the canonical one).

    Returns:
        ``betas expression global_orient transl neck_pose jaw_pose leye_pose reye_pose``
        and ``static_offset`` [V, 3] (a template offset, not an smplx argument) when present.
    """
    if "shape" not in data and betas is None:
        raise AvatarkitError(f"{path}: key 'shape' missing and no canonical_flame_param.npz to take it from")
    eyes = _vector(data, "eyes_pose", 6, path, default=True)
    out = {
        "betas": _vector(data, "shape", None, path, False) if "shape" in data else betas,
        "expression": _vector(data, "expr", None, path, False),
        "global_orient": _vector(data, "rotation", 3, path, False),
        "transl": _vector(data, "translation", 3, path, False),
        "neck_pose": _vector(data, "neck_pose", 3, path, True),
        "jaw_pose": _vector(data, "jaw_pose", 3, path, True),
        "leye_pose": eyes[:3].copy(),
        "reye_pose": eyes[3:].copy(),
    }
    if "static_offset" in data:
        out["static_offset"] = data["static_offset"].astype(np.float32).reshape(-1, 3)
    return out


def smpl_npz_to_smplx(data: dict[str, np.ndarray], path: Path) -> dict[str, np.ndarray]:
    """avatarkit's SMPL npz (``betas global_orient body_pose transl``) to smplx names."""
    return {
        "betas": _vector(data, "betas", None, path, False),
        "global_orient": _vector(data, "global_orient", 3, path, False),
        "body_pose": _vector(data, "body_pose", 69, path, False),
        "transl": _vector(data, "transl", 3, path, True),
    }


def find_body_model(root: Path, kind: str) -> Path | None:
    """The model file in ``root/body_model/``, preferring one named after ``kind``."""
    folder = root / "body_model"
    if not folder.is_dir():
        return None
    files = sorted(p for p in folder.iterdir() if p.suffix in _MODEL_SUFFIXES and p.is_file())
    named = [p for p in files if kind in p.name.lower()]
    return (named or files or [None])[0]


@DATASETS.register("nersemble")
class NersembleFormat(DatasetFormat):
    """Multi-view frames in the GaussianAvatars layout (or avatarkit's SMPL variant)."""

    @dataclass
    class Config:
        """Settings of the ``nersemble`` format.

        Attributes:
            root: folder holding ``transforms_{train,val,test}.json``.
            background: RGB in 0..1 behind RGBA images (GaussianAvatars uses white).
            cache_mb: bound of the decoded-image cache, in MiB.
        """

        root: str = ""
        background: tuple[float, float, float] = (1.0, 1.0, 1.0)
        cache_mb: float = 512.0

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        self.root = Path(cfg.root).expanduser()
        if not (self.root / "transforms_train.json").is_file():
            raise AvatarkitError(f"{self.root / 'transforms_train.json'}: missing; 'data.root' must name a nersemble-layout folder")
        self._param_files: dict[int, Path] = {}
        self._kind: str | None = None
        for split in SPLITS:
            self._frames[split] = self._read_split(split)
        self._params: dict[int, dict[str, np.ndarray]] = {}
        self._canonical_betas: np.ndarray | None = None

    @property
    def body_kind(self) -> str:
        return self._kind or "flame"

    @property
    def body_model_path(self) -> Path | None:
        return find_body_model(self.root, self.body_kind)

    def body_params(self, timestep: int) -> dict[str, np.ndarray]:
        if timestep not in self._params:
            path = self._param_files.get(timestep)
            if path is None:
                raise AvatarkitError(f"{self.root}: no frame lists timestep {timestep}")
            data = _read_npz(path)
            if self.body_kind == "smpl":
                self._params[timestep] = smpl_npz_to_smplx(data, path)
            else:
                self._params[timestep] = flame_npz_to_smplx(data, path, self._canonical_shape())
        return {k: v.copy() for k, v in self._params[timestep].items()}

    def _canonical_shape(self) -> np.ndarray | None:
        """``shape`` of canonical_flame_param.npz, used where per-timestep files lack it."""
        path = self.root / "canonical_flame_param.npz"
        if self._canonical_betas is None and path.is_file():
            data = _read_npz(path)
            if "shape" in data:
                self._canonical_betas = _vector(data, "shape", None, path, False)
        return self._canonical_betas

    def _params_source(self, timestep: int) -> str:
        return str(self._param_files.get(timestep, f"timestep {timestep}"))

    def _read_split(self, split: str) -> list[Frame]:
        path = self.root / f"transforms_{split}.json"
        if not path.is_file():
            return []
        try:
            top = json_text.load(path, "transforms file")
        except OSError as exc:
            raise AvatarkitError(f"{path}: cannot be read ({exc.strerror or exc})") from exc
        entries = top.get("frames") if isinstance(top, dict) else None
        if not isinstance(entries, list):
            raise AvatarkitError(f"{path}: expected a 'frames' list at the top level")
        parsed = [self._parse_frame(e, top, split, f"{path} frames[{i}]") for i, e in enumerate(entries)]
        return self._assign_timesteps(parsed, path)

    def _parse_frame(self, entry: Any, top: dict, split: str, where: str) -> tuple[Frame, Path]:
        if not isinstance(entry, dict):
            raise AvatarkitError(f"{where}: expected an object with 'file_path', 'transform_matrix', ..., got {entry!r}")
        for key in ("file_path", "transform_matrix"):
            if key not in entry:
                raise AvatarkitError(f"{where}: key '{key}' missing")
        kind = "smpl" if "smpl_param_path" in entry else "flame"
        param_key = f"{kind}_param_path"
        if param_key not in entry:
            raise AvatarkitError(f"{where}: needs 'flame_param_path' (FLAME) or 'smpl_param_path' (SMPL)")
        if self._kind not in (None, kind):
            raise AvatarkitError(f"{where}: lists '{param_key}' but earlier frames use {self._kind} parameters")
        self._kind = kind
        image = _resolve(self._listed(entry, "file_path", where))
        mask = _resolve(self._listed(entry, "fg_mask_path", where)) if entry.get("fg_mask_path") else None
        w, h = _get(entry, top, "w"), _get(entry, top, "h")
        if w is None or h is None:
            w, h = image_size(image)  # the json lists none: the image header's
        w = _number(w, "w", where, positive=True, integer=True)
        h = _number(h, "h", where, positive=True, integer=True)
        c2w = _camera_to_world(entry["transform_matrix"], where)
        frame = Frame(
            image_path=image,
            mask_path=mask,
            K=_readonly(_intrinsics(entry, top, w, h, where)),
            w2c=_readonly(opengl_c2w_to_opencv_w2c(c2w)),
            width=w,
            height=h,
            timestep=_number(entry.get("timestep_index", 0), "timestep_index", where, integer=True),
            camera=_number(entry.get("camera_index", 0), "camera_index", where, integer=True),
            split=split,
        )
        return frame, self._listed(entry, param_key, where)

    def _listed(self, entry: dict, key: str, where: str) -> Path:
        """A path the json lists, below the root or in a sequence folder beside it (UNION datasets)."""
        return listed_path(self.root, _path_value(entry, key, where), where, key, siblings=True)

    def _assign_timesteps(self, parsed: list[tuple[Frame, Path]], json_path: Path) -> list[Frame]:
        """Registers each frame's parameter file under its timestep.

        Splits that number their timesteps from 0 again for other poses (as
        GaussianAvatars' test split may) are shifted past the timesteps seen so far,
        so ``body_params`` stays one function of the timestep.
        """
        clash = any(self._param_files.get(f.timestep, p) != p for f, p in parsed)
        shift = (max(self._param_files) + 1) if clash and self._param_files else 0
        frames = []
        for frame, param_path in parsed:
            if shift:
                frame = replace(frame, timestep=frame.timestep + shift)
            known = self._param_files.setdefault(frame.timestep, param_path)
            if known != param_path:
                raise AvatarkitError(f"{json_path}: 'timestep_index' {frame.timestep} names both {known} and {param_path}; "
                                     "each timestep has one parameter file")  # fmt: skip
            frames.append(frame)
        return frames


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)  # frames are shared records; a stray in-place edit would move a camera
    return a
