"""Writes model files in the official SMPL and FLAME layouts, for tests and synthetic subjects.

Layout (keys, dtypes, shapes) as in the official files:

========================  ==================  ==================================================
key                       dtype               shape / content
========================  ==================  ==================================================
``v_template``            float64             [V, 3]
``f``                     uint32              [F, 3]
``shapedirs``             float64 (chumpy)    [V, 3, C]; FLAME: 300 shape then 100 expression
``posedirs``              float64             [V, 3, 9·(J-1)]
``J_regressor``           float64 (csc)       [J, V] (scipy sparse in pickles, dense in npz)
``J``                     float64             [J, 3] rest joints
``weights``               float64             [V, J]
``kintree_table``         int64               [2, J]; row 0 parents (root 4294967295), row 1 ids
``bs_style``/``bs_type``  str                 ``lbs`` / ``lrotmin``
========================  ==================  ==================================================

Pickles are protocol 2 with the class names of the Python-2 originals (``chumpy.ch.Ch``
holding ``shapedirs``, ``scipy.sparse.csc.csc_matrix``, ``numpy.core.multiarray``) and
byte strings as Python-2 ``str``, so they exercise the same loading path; no chumpy is
needed to write or read them. ``.npz`` files hold the same keys as plain arrays.

Float arrays are float64 holding float32-representable values: smplx rounds every array
through float32 when it loads a file, so only such values let a float64 comparison with
smplx reach 1e-10 (official files do not have this property).

Extra keys: ``avatarkit_regions`` (int32 per vertex, labels in ``regions.REGIONS``) and,
for FLAME, ``avatarkit_num_betas`` (how many ``shapedirs`` components are shape).

Variants: ``procedural`` (seeded synthetic meshes, built in about a second) and ``anny``
(derived from the Anny body model, see ``files/anny.py``).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse

from avatarkit.body_models.flame import SHAPE_SPLIT_KEY
from avatarkit.safe_io.pickles import Ch, dump_pickle
from avatarkit.body_models.regions import REGIONS_KEY
from avatarkit.atomic import replacing
from avatarkit.errors import AvatarkitError
from avatarkit.paths import cache_dir

#: Bumped whenever generated geometry changes, so cached files are rebuilt.
GENERATOR_VERSION = 3
FLAME_PARENTS = [-1, 0, 1, 1, 1]
SMPL_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
_ROOT_PARENT = 4294967295  # how the official files mark the root's parent (uint32 max)


def _f64(array: np.ndarray) -> np.ndarray:
    single = np.ascontiguousarray(array, dtype=np.float32)
    single[np.abs(single) < np.finfo(np.float32).tiny] = 0  # denormals slow every matmul down
    return single.astype(np.float64)


def pack(arrays: dict[str, np.ndarray], parents: list[int], fmt: str) -> dict[str, Any]:
    """Puts generated arrays into the official key layout.

    Args:
        arrays: ``v_template``, ``f``, ``shapedirs``, ``posedirs``, ``J_regressor``
            (dense), ``weights`` and any extra ``avatarkit_*`` keys.
        parents: parent of each joint, -1 for the root.
        fmt: ``pkl`` (chumpy ``shapedirs``, sparse regressor) or ``npz`` (plain arrays).
    """
    kintree = np.array([[_ROOT_PARENT] + parents[1:], list(range(len(parents)))], dtype=np.int64)
    regressor = _f64(arrays["J_regressor"])
    v_template = _f64(arrays["v_template"])
    shapedirs = _f64(arrays["shapedirs"])
    out: dict[str, Any] = {
        "v_template": v_template,
        "f": np.asarray(arrays["f"], dtype=np.uint32),
        "shapedirs": Ch(shapedirs) if fmt == "pkl" else shapedirs,
        "posedirs": _f64(arrays["posedirs"]),
        "J_regressor": scipy.sparse.csc_matrix(regressor) if fmt == "pkl" else regressor,
        "J": regressor @ v_template,
        "weights": _f64(arrays["weights"]),
        "kintree_table": kintree,
        "bs_style": "lbs" if fmt == "pkl" else np.array("lbs"),
        "bs_type": "lrotmin" if fmt == "pkl" else np.array("lrotmin"),
    }
    for key, value in arrays.items():
        if key.startswith("avatarkit_"):
            out[key] = np.asarray(value)
    return out


def save(data: dict[str, Any], path: Path, fmt: str) -> Path:
    """Writes packed arrays atomically (readers never see a half-written file)."""
    if fmt not in ("pkl", "npz"):
        raise AvatarkitError(f"model file format must be 'pkl' or 'npz', got {fmt!r}")
    if path.suffix != f".{fmt}":
        raise AvatarkitError(f"{path}: a {fmt} model file must end in .{fmt}")
    with replacing(path) as tmp:
        if fmt == "pkl":
            dump_pickle(data, tmp)
        else:
            np.savez(tmp, **data)
    return path


def _target(path: str | os.PathLike, default_name: str, fmt: str) -> Path:
    path = Path(path)
    return path / f"{default_name}.{fmt}" if path.is_dir() else path


def write_flame(
    path: str | os.PathLike,
    variant: str = "procedural",
    fmt: str = "pkl",
    num_betas: int = 300,
    num_expression: int = 100,
    seed: int = 0,
) -> Path:
    """Writes a FLAME-layout model file.

    Args:
        path: the file (``.pkl``/``.npz``) or an existing folder (``generic_model.<fmt>`` in it).
        variant: ``procedural`` or ``anny``.
        fmt: ``pkl`` or ``npz``.
        num_betas: shape components; 300 with expressions keeps smplx's FLAME layout.
        num_expression: expression components.
        seed: random seed of the synthetic blendshapes.

    Returns:
        The written file.
    """
    if variant == "procedural":
        from avatarkit.body_models.files.procedural import flame_arrays

        arrays = flame_arrays(num_betas, num_expression, seed)
    elif variant == "anny":
        from avatarkit.body_models.files.anny import flame_arrays_from_anny

        arrays = flame_arrays_from_anny(num_betas, num_expression, seed)
    else:
        raise AvatarkitError(f"unknown model file variant {variant!r}; use 'procedural' or 'anny'")
    arrays[SHAPE_SPLIT_KEY] = np.array(num_betas, dtype=np.int64)
    arrays[REGIONS_KEY] = np.asarray(arrays[REGIONS_KEY], dtype=np.int32)
    return save(pack(arrays, FLAME_PARENTS, fmt), _target(path, "generic_model", fmt), fmt)


def write_smpl(
    path: str | os.PathLike,
    variant: str = "procedural",
    fmt: str = "pkl",
    gender: str = "neutral",
    num_betas: int = 10,
    seed: int = 0,
) -> Path:
    """Writes an SMPL-layout model file.

    Args:
        path: the file (``.pkl``/``.npz``) or an existing folder (``SMPL_<GENDER>.<fmt>`` in it).
        variant: ``procedural`` or ``anny``.
        fmt: ``pkl`` or ``npz``.
        gender: ``neutral``, ``female`` or ``male`` (the procedural body ignores it).
        num_betas: shape components.
        seed: random seed of the synthetic blendshapes.

    Returns:
        The written file.
    """
    if variant == "procedural":
        from avatarkit.body_models.files.procedural_body import smpl_arrays

        arrays = smpl_arrays(num_betas, seed)
    elif variant == "anny":
        from avatarkit.body_models.files.anny import smpl_arrays_from_anny

        arrays = smpl_arrays_from_anny(num_betas, gender, seed)
    else:
        raise AvatarkitError(f"unknown model file variant {variant!r}; use 'procedural' or 'anny'")
    arrays[REGIONS_KEY] = np.asarray(arrays[REGIONS_KEY], dtype=np.int32)
    return save(pack(arrays, SMPL_PARENTS, fmt), _target(path, f"SMPL_{gender.upper()}", fmt), fmt)


#: kind → (writer, the counts in the cached file's name) of ``default_model_file``.
DEFAULT_FILES = {"flame": (write_flame, "s300_e100"), "smpl": (write_smpl, "neutral_b10")}


def default_model_file(kind: str) -> Path:
    """The cached generated model file for ``kind`` (``flame`` or ``smpl``), built on first use.

    Anny-derived when the optional ``anny`` package is installed (the subject looks like a
    person), procedural otherwise. Files live under ``cache_dir("models")``, named by
    variant, counts, seed and ``GENERATOR_VERSION``. An Anny-derived file is built in a
    child process: Anny's models and derived data take over a gigabyte, which a process
    does not hand back, so building it inside a training run doubled that run's peak memory.
    """
    from avatarkit.body_models.files.anny import anny_available

    variant = "anny" if anny_available() else "procedural"
    if kind not in DEFAULT_FILES:
        raise AvatarkitError(f"no default model file for {kind!r}; use 'flame' or 'smpl'")
    write, counts = DEFAULT_FILES[kind]
    path = cache_dir("models") / f"{kind}_{variant}_{counts}_seed0_v{GENERATOR_VERSION}.pkl"
    if path.is_file():
        return path
    if variant == "procedural":
        return write(path, variant=variant)
    print(f"avatarkit: building the Anny-derived {kind.upper()} model file, once (about 2 minutes): {path}",
          file=sys.stderr, flush=True)  # fmt: skip
    build_in_child(kind, path)
    return path


def build_in_child(kind: str, path: Path) -> None:
    """Runs ``python -m avatarkit.body_models.files KIND PATH`` with this interpreter and this
    ``avatarkit`` (a subprocess, not multiprocessing, so no ``__main__`` guard is needed)."""
    import avatarkit

    package_root = str(Path(avatarkit.__file__).resolve().parents[1])
    env = os.environ | {"PYTHONPATH": os.pathsep.join(filter(None, [package_root, os.environ.get("PYTHONPATH")]))}
    done = subprocess.run([sys.executable, "-m", "avatarkit.body_models.files", kind, str(path)],
                          env=env, capture_output=True, text=True)  # fmt: skip
    if done.returncode != 0 or not path.is_file():
        said = done.stderr.strip().splitlines()[-1:] or [f"exit status {done.returncode}"]
        raise AvatarkitError(f"building {path} from Anny failed: {said[0]}")
