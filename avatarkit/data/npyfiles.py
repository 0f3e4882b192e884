"""Reading ``.npy``/``.npz`` data files without running code.

ZJU-MoCap stores ``annots.npy`` and its per-frame SMPL files as pickled dicts inside
``.npy`` files (``np.load(..., allow_pickle=True).item()``). Here the pickle is read with
an unpickler that resolves only numpy's array classes and plain containers, so a crafted
file cannot run code; anything else is refused with the file's name.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np

from avatarkit.body_models.pickles import SafeUnpickler
from avatarkit.errors import AvatarkitError


class _DataUnpickler(SafeUnpickler):
    """:class:`SafeUnpickler` without scipy or chumpy: numpy arrays, scalars and containers."""

    def find_class(self, module: str, name: str) -> Any:
        if module.startswith(("scipy", "chumpy")):
            raise AvatarkitError(f"{self.path}: refused to load class {module}.{name}: data files may hold only numpy arrays")
        try:
            return super().find_class(module, name)
        except AvatarkitError:
            raise AvatarkitError(
                f"{self.path}: refused to load class {module}.{name}: data files may hold only numpy arrays, "
                "numbers, strings, lists and dicts"
            ) from None


def load_npy(path: Path) -> Any:
    """The contents of a ``.npy`` file: an array, or the object a pickled 0-d array holds.

    Args:
        path: the file.

    Returns:
        The array; for object arrays of one element (a pickled dict), that element.
    """
    path = Path(path)
    if not path.is_file():
        raise AvatarkitError(f"{path}: file missing")
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            if not dtype.hasobject:
                f.seek(0)
                return np.load(f, allow_pickle=False)
            array = _DataUnpickler(f, path).load()
    except AvatarkitError:
        raise
    except (ValueError, OSError, EOFError, pickle.UnpicklingError, TypeError, KeyError, IndexError) as exc:
        raise AvatarkitError(f"{path}: cannot be read as .npy ({type(exc).__name__}: {exc})") from exc
    if isinstance(array, np.ndarray) and array.dtype.hasobject and array.size == 1 and not shape:
        return array.item()
    return array


def load_npz(path: Path) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file; object arrays (pickles) are refused."""
    path = Path(path)
    if not path.is_file():
        raise AvatarkitError(f"{path}: file missing")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: np.asarray(data[k]) for k in data.files}
    except Exception as exc:  # zip errors and refused object arrays alike mean an unusable file
        raise AvatarkitError(f"{path}: cannot be read as npz ({type(exc).__name__}: {exc})") from exc


def save_pickled_npy(path: Path, obj: Any) -> None:
    """Writes ``obj`` (a dict of arrays) as numpy does for ``np.save(path, obj)``: a pickled 0-d array."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.save(path, np.array(obj, dtype=object), allow_pickle=True)
