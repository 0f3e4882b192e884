"""SMPL parameters from dataset files, checked and put into smplx argument names.

Every body format hands the trainer ``betas [S]``, ``global_orient [3]``, ``body_pose
[69]`` and ``transl [3]`` (float32, unbatched) for a timestep. This module checks the
arrays a file holds and converts ZJU-MoCap's ``Rh``/``Th`` convention.

ZJU-MoCap (EasyMocap) places a body as ``v_world = R(Rh) · M(poses, shapes) + Th``: the
SMPL mesh ``M`` posed without translation is rotated about the *origin*. smplx's
``global_orient`` rotates about the pelvis joint ``j0`` of the shaped rest mesh instead:
``v = R(g) · (M0 - j0) + j0 + transl``, where ``M0`` is the mesh with a zero root
rotation. With ``R(g) = R(Rh) · R(poses[:3])`` both agree for every vertex when

    transl = Th + R(Rh) · j0 - j0,

and ``j0 = J_regressor[0] · (v_template + shapedirs · betas)`` depends on the shape only
(pose correctives never move the root joint).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from avatarkit.errors import AvatarkitError

SMPL_SIZES = {"global_orient": 3, "body_pose": 69, "transl": 3}


def numeric(value: Any, key: str, where: str | Path) -> np.ndarray:
    """``value`` as a float64 array; refuses strings, objects and NaN/Inf."""
    try:
        array = np.asarray(value)
    except Exception as exc:  # ragged lists
        raise AvatarkitError(f"{where}: '{key}' is not an array of numbers ({exc})") from exc
    if array.dtype.kind not in "fiub":
        raise AvatarkitError(f"{where}: '{key}' holds {array.dtype} values, expected numbers")
    array = array.astype(np.float64)
    if array.size == 0:
        raise AvatarkitError(f"{where}: '{key}' is empty")
    if not np.isfinite(array).all():
        raise AvatarkitError(f"{where}: '{key}' has {int((~np.isfinite(array)).sum())} NaN/Inf value(s)")
    return array


def per_frame(value: Any, key: str, size: int | None, n_frames: int, where: str | Path) -> np.ndarray:
    """A per-frame array ``[T, size]`` (``[T, ...]`` flattened per frame) with ``T == n_frames``.

    Args:
        value: the file's array.
        key: its key, for messages.
        size: values per frame (None: any, the same for every frame).
        n_frames: frames the file must hold.
        where: the file, for messages.
    """
    array = numeric(value, key, where)
    if array.ndim == 1 and n_frames == 1:
        array = array[None]
    if array.ndim < 2 or array.shape[0] != n_frames:
        raise AvatarkitError(f"{where}: '{key}' has shape {list(array.shape)}, expected {n_frames} frames first")
    array = array.reshape(n_frames, -1)
    if size is not None and array.shape[1] != size:
        raise AvatarkitError(f"{where}: '{key}' has {array.shape[1]} values per frame, expected {size}")
    return array


def shape_vector(value: Any, key: str, where: str | Path) -> np.ndarray:
    """Shape coefficients ``[S]`` from ``[S]``, ``[1, S]`` or per-frame ``[T, S]`` (the first frame's)."""
    array = numeric(value, key, where)
    if array.ndim > 2:
        raise AvatarkitError(f"{where}: '{key}' has shape {list(array.shape)}, expected [S], [1, S] or [T, S]")
    return array.reshape(-1) if array.ndim < 2 else array[0]


def smpl_record(betas: np.ndarray, global_orient: np.ndarray, body_pose: np.ndarray, transl: np.ndarray) -> dict[str, np.ndarray]:
    """One timestep's parameters in smplx names, float32."""
    return {
        "betas": np.asarray(betas, np.float32).reshape(-1),
        "global_orient": np.asarray(global_orient, np.float32).reshape(3),
        "body_pose": np.asarray(body_pose, np.float32).reshape(69),
        "transl": np.asarray(transl, np.float32).reshape(3),
    }


@lru_cache(maxsize=8)
def _pelvis_rows(path: str, mtime: float) -> tuple[np.ndarray, np.ndarray]:
    """``(j0 of the template [3], d j0 / d betas [3, C])`` from a model file's J_regressor."""
    from avatarkit.body_models.model_file import load_model_file

    data = load_model_file(path, num_joints=24)
    row = np.asarray(data["J_regressor"], np.float64)[0]  # [V]
    template = row @ np.asarray(data["v_template"], np.float64)  # [3]
    dirs = np.einsum("v,vkc->kc", row, np.asarray(data["shapedirs"], np.float64))  # [3, C]
    return template, dirs


def pelvis_joint(model_path: str | Path, betas: np.ndarray) -> np.ndarray:
    """The root joint of the shaped rest mesh, ``J_regressor[0] · (v_template + shapedirs · betas)``. [3]

    Args:
        model_path: an SMPL-layout ``.pkl``/``.npz``.
        betas: shape coefficients; those past the file's count are refused. [S]
    """
    path = Path(model_path)
    template, dirs = _pelvis_rows(str(path), path.stat().st_mtime)
    betas = np.asarray(betas, np.float64).reshape(-1)
    if len(betas) > dirs.shape[1]:
        raise AvatarkitError(f"{path}: the model has {dirs.shape[1]} shape components, the data gives {len(betas)} betas")
    return template + dirs[:, : len(betas)] @ betas


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues: axis-angle [3] to a rotation matrix [3, 3] (float64)."""
    return cv2.Rodrigues(np.asarray(rotvec, np.float64).reshape(3, 1))[0]


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotvec_to_matrix`. [3, 3] -> [3]"""
    return cv2.Rodrigues(np.asarray(R, np.float64))[0].reshape(3)


def zju_to_smplx(Rh: np.ndarray, Th: np.ndarray, poses: np.ndarray, shapes: np.ndarray, pelvis: np.ndarray) -> dict[str, np.ndarray]:
    """ZJU-MoCap's ``Rh, Th, poses, shapes`` as smplx ``global_orient, transl, body_pose, betas``.

    Args:
        Rh: rotation about the world origin, axis-angle. [3]
        Th: translation after it, metres. [3]
        poses: SMPL pose, root (usually zero) then 23 joints. [72]
        shapes: shape coefficients. [S]
        pelvis: :func:`pelvis_joint` of ``shapes``. [3]
    """
    R = rotvec_to_matrix(Rh) @ rotvec_to_matrix(poses[:3])
    transl = np.asarray(Th, np.float64) + rotvec_to_matrix(Rh) @ pelvis - pelvis
    return smpl_record(shapes, matrix_to_rotvec(R), poses[3:], transl)


def smplx_to_zju(params: dict[str, np.ndarray], pelvis: np.ndarray) -> dict[str, np.ndarray]:
    """Inverse of :func:`zju_to_smplx` with a zero root in ``poses``, as the files store it.

    Returns:
        ``Rh [1, 3]``, ``Th [1, 3]``, ``poses [1, 72]``, ``shapes [1, S]``, float64.
    """
    R = rotvec_to_matrix(params["global_orient"])
    Th = np.asarray(params["transl"], np.float64) - R @ pelvis + pelvis
    poses = np.concatenate([np.zeros(3), np.asarray(params["body_pose"], np.float64).reshape(69)])
    return {"Rh": matrix_to_rotvec(R)[None], "Th": Th[None], "poses": poses[None],
            "shapes": np.asarray(params["betas"], np.float64)[None]}  # fmt: skip


def transform_smpl(params: dict[str, np.ndarray], M: np.ndarray, pelvis: np.ndarray) -> dict[str, np.ndarray]:
    """SMPL parameters of the same body after the rigid world motion ``x -> M x``.

    smplx places ``v = R(g)(M0 - j0) + j0 + transl``; moved, ``R' = M_R R(g)`` and
    ``transl' = M_R (j0 + transl) + M_t - j0``.

    Args:
        params: smplx-named parameters of one timestep.
        M: rigid transform (rotation and translation only). [4, 4]
        pelvis: :func:`pelvis_joint` of ``params["betas"]``. [3]
    """
    M = np.asarray(M, np.float64)
    R = M[:3, :3] @ rotvec_to_matrix(params["global_orient"])
    transl = M[:3, :3] @ (pelvis + np.asarray(params["transl"], np.float64)) + M[:3, 3] - pelvis
    return smpl_record(params["betas"], matrix_to_rotvec(R), params["body_pose"], transl)
