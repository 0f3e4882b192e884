"""Finding, loading and checking SMPL/FLAME model files (``.pkl`` or ``.npz``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
import scipy.sparse

from avatarkit.safe_io.npyfiles import MAX_ARRAY_BYTES, load_npz
from avatarkit.safe_io.pickles import load_pickle
from avatarkit.body_models.regions import REGIONS, REGIONS_KEY
from avatarkit.errors import AvatarkitError

#: Keys every SMPL-layout file holds, with their shapes. Letters are sizes that the file
#: chooses (V vertices, F faces, C blendshapes) or that the model fixes (J joints,
#: P = 9·(J-1) pose-corrective features).
REQUIRED_KEYS: dict[str, tuple[str, ...]] = {
    "v_template": ("V", "3"),
    "f": ("F", "3"),
    "shapedirs": ("V", "3", "C"),
    "posedirs": ("V", "3", "P"),
    "J_regressor": ("J", "V"),
    "weights": ("V", "J"),
    "kintree_table": ("2", "J"),
}


def resolve(model_path: str, kind: str, candidates: Sequence[str]) -> Path:
    """The model file that ``model_path`` names: the file itself or one inside a folder.

    Args:
        model_path: a ``.pkl``/``.npz`` file or a folder holding one of ``candidates``.
        kind: model name, for messages.
        candidates: file names to try inside a folder, best first.
    """
    if not model_path:
        raise AvatarkitError(f"{kind}: no model_path given (a .pkl/.npz model file or a folder holding one)")
    path = Path(model_path).expanduser()
    if path.is_dir():
        for name in candidates:
            if (path / name).is_file():
                return path / name
        raise AvatarkitError(f"{path}: no {kind} model file in this folder; looked for {', '.join(candidates)}")
    if not path.is_file():
        raise AvatarkitError(f"{path}: {kind} model file not found")
    return path


def _read(path: Path) -> dict[str, Any]:
    if path.suffix == ".npz":
        return load_npz(path)  # headers checked before any array is read
    if path.suffix == ".pkl":
        return load_pickle(path)
    raise AvatarkitError(f"{path}: model files must end in .pkl or .npz")


def load_model_file(path: str | Path, num_joints: int) -> dict[str, Any]:
    """Loads an SMPL-layout model file as plain arrays and checks every key's shape.

    Args:
        path: the ``.pkl`` or ``.npz`` file.
        num_joints: joints the model has (24 for SMPL, 5 for FLAME).

    Returns:
        The file's arrays; ``J_regressor`` dense, float arrays float64.
    """
    path = Path(path)
    data = _read(path)
    missing = [key for key in REQUIRED_KEYS if key not in data]
    if missing:
        raise AvatarkitError(f"{path}: missing key(s) {missing}; found {sorted(data)}")
    for key, value in list(data.items()):
        if scipy.sparse.issparse(value):
            rows, cols = value.shape
            if rows * cols * 8 > MAX_ARRAY_BYTES:
                raise AvatarkitError(f"{path}: key '{key}' declares a sparse [{rows}, {cols}], {rows * cols * 8} bytes "
                                     f"as the dense array it becomes, more than the {MAX_ARRAY_BYTES} a model file may hold")  # fmt: skip
            data[key] = value.toarray()
    sizes = {"J": num_joints, "P": 9 * (num_joints - 1), "3": 3, "2": 2}
    for key, dims in REQUIRED_KEYS.items():
        value = np.asarray(data[key])
        found = tuple(value.shape)
        expected = []
        for dim, size in zip(dims, found + (None,) * len(dims)):
            if dim not in sizes and size is not None:
                sizes[dim] = size  # the first key that has this dimension fixes it
            expected.append(sizes.get(dim, dim))
        if len(found) != len(dims) or any(e != f for e, f in zip(expected, found)):
            shown = "[" + ", ".join(str(e) for e in expected) + "]"
            raise AvatarkitError(f"{path}: key '{key}' must have shape {shown}, found {list(found)}")
        if value.dtype.kind not in "fiu":
            raise AvatarkitError(f"{path}: key '{key}' holds {value.dtype} values, expected numbers")
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            raise AvatarkitError(f"{path}: key '{key}' holds {int((~np.isfinite(value)).sum())} NaN/Inf value(s)")
        data[key] = value.astype(np.float64) if value.dtype.kind == "f" else value
    _check_indices(data, path, num_joints)
    _check_regions(data, path)
    return data


def _check_regions(data: dict[str, Any], path: Path) -> None:
    """The optional region labels: one integer of ``regions.REGIONS`` per vertex."""
    if REGIONS_KEY not in data:
        return
    labels, V = np.asarray(data[REGIONS_KEY]), len(data["v_template"])
    if labels.shape != (V,) or labels.dtype.kind not in "iu":
        raise AvatarkitError(f"{path}: key '{REGIONS_KEY}' must be [{V}] integers, found {labels.dtype} {list(labels.shape)}")
    known = sorted(REGIONS.values())
    if labels.size and (labels.min() < known[0] or labels.max() > known[-1]):
        raise AvatarkitError(
            f"{path}: key '{REGIONS_KEY}' holds labels {labels.min()}..{labels.max()}, expected {known[0]}..{known[-1]}"
        )


def _check_indices(data: dict[str, Any], path: Path, num_joints: int) -> None:
    """Face corners must name vertices, and every joint's parent an earlier joint (or the root)."""
    faces, vertices = np.asarray(data["f"]), len(data["v_template"])
    if faces.size and (faces.min() < 0 or faces.max() >= vertices):
        raise AvatarkitError(f"{path}: key 'f' indexes vertices {faces.min()}..{faces.max()}, the file has {vertices}")
    parents = np.asarray(data["kintree_table"], np.int64)[0, 1:]
    if ((parents < 0) | (parents >= np.arange(1, num_joints))).any():
        raise AvatarkitError(
            f"{path}: key 'kintree_table' row 0 must give each joint an earlier parent, found {parents.tolist()}"
        )
