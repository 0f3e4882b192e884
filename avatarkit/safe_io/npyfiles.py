"""Reading ``.npy``/``.npz`` data files without running code.

ZJU-MoCap stores ``annots.npy`` and its per-frame SMPL files as pickled dicts inside
``.npy`` files (``np.load(..., allow_pickle=True).item()``). Here the pickle is read with
an unpickler that resolves only numpy's array classes and plain containers, so a crafted
file cannot run code; anything else is refused with the file's name.
"""

from __future__ import annotations

import math
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from avatarkit.safe_io.pickles import SafeUnpickler, checked_stream
from avatarkit.errors import AvatarkitError
from avatarkit.safe_io.files import require_file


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


#: Largest array a data file may declare unless its reader says otherwise.
MAX_ARRAY_BYTES = 1 << 30
#: Deflate cannot expand data by more than about 1032:1; a member that claims more lies.
_MAX_DEFLATE_RATIO = 1100


def _read_header(f: Any) -> tuple[tuple[int, ...], bool, np.dtype]:
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(f)
    return np.lib.format.read_array_header_2_0(f, max_header_size=10000)


def check_declared(where: str, shape: tuple[int, ...], dtype: np.dtype, available: int, max_bytes: int,
                   expected: tuple[int | None, ...] | None = None) -> None:  # fmt: skip
    """Refuses an array header whose size the file cannot hold, that exceeds ``max_bytes``, or
    whose shape is not ``expected`` (None entries match any size), before anything is allocated.

    Args:
        where: the file (and key), for messages.
        shape, dtype: what the header declares.
        available: bytes the file (or zip member) holds after the header.
        max_bytes: the reader's bound.
        expected: the shape the reader needs, or None.
    """
    if expected is not None and (len(shape) != len(expected) or any(e is not None and e != s for e, s in zip(expected, shape))):
        shown = "[" + ", ".join("N" if e is None else str(e) for e in expected) + "]"
        raise AvatarkitError(f"{where}: the header declares shape {list(shape)}, expected {shown}")
    if dtype.hasobject:
        return  # pickled objects: their bytes are in the file, read by the restricted unpickler
    nbytes = math.prod(shape) * dtype.itemsize
    if nbytes > available:
        raise AvatarkitError(f"{where}: the header declares {list(shape)} {dtype} ({nbytes} bytes), the file holds "
                             f"only {available}; truncated or damaged")  # fmt: skip
    if nbytes > max_bytes:
        raise AvatarkitError(f"{where}: the header declares {list(shape)} {dtype} ({nbytes} bytes), more than the "
                             f"{max_bytes} bytes this file may hold")  # fmt: skip


def _regular(path: Path) -> Path:
    """``path`` if it is a regular file; a FIFO, a device or a folder is named for what it is."""
    if not path.is_file():
        if os.path.lexists(path):
            require_file(path, "numpy file")
        raise AvatarkitError(f"{path}: file missing")
    return path


def load_npy(path: Path, expected: tuple[int | None, ...] | None = None, max_bytes: int = MAX_ARRAY_BYTES) -> Any:
    """The contents of a ``.npy`` file: an array, or the object a pickled 0-d array holds.

    The header is checked against the file's size, ``max_bytes`` and ``expected`` first.

    Args:
        path: the file.
        expected: the array's shape (None entries: any size), or None for any.
        max_bytes: the largest array accepted.

    Returns:
        The array; for object arrays of one element (a pickled dict), that element.
    """
    path = _regular(Path(path))
    try:
        with open(path, "rb") as f:
            shape, fortran, dtype = _read_header(f)
            check_declared(str(path), shape, dtype, path.stat().st_size - f.tell(), max_bytes, expected)
            if not dtype.hasobject:
                f.seek(0)
                return np.load(f, allow_pickle=False)
            array = _DataUnpickler(checked_stream(f, path), path).load()
    except AvatarkitError:
        raise
    except (ValueError, OSError, EOFError, pickle.UnpicklingError, TypeError, KeyError, IndexError) as exc:
        raise AvatarkitError(f"{path}: cannot be read as .npy ({type(exc).__name__}: {exc})") from exc
    if isinstance(array, np.ndarray) and array.dtype.hasobject and array.size == 1 and not shape:
        return array.item()
    return array


def npz_headers(path: Path, max_bytes: int = MAX_ARRAY_BYTES) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Each array's declared shape and dtype, read from its header only, every size checked.

    A member's declared size must fit what it can hold (its stored bytes, or what deflate
    can expand them to) and its array header must fit the member.
    """
    path = Path(path)
    headers = {}
    try:
        with zipfile.ZipFile(path) as archive:
            for info in archive.infolist():
                key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                where = f"{path} member '{info.filename}'"
                limit = info.compress_size * (_MAX_DEFLATE_RATIO if info.compress_type != zipfile.ZIP_STORED else 1)
                if info.file_size > limit + 1024:
                    raise AvatarkitError(f"{where}: declares {info.file_size} bytes from {info.compress_size} stored; damaged")
                with archive.open(info) as f:
                    shape, _, dtype = _read_header(f)
                    header = f.tell()
                check_declared(f"{path} key '{key}'", shape, dtype, info.file_size - header, max_bytes)
                headers[key] = (shape, dtype)
    except AvatarkitError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError, NotImplementedError) as exc:
        raise AvatarkitError(f"{path}: cannot be read as npz ({type(exc).__name__}: {exc})") from exc
    return headers


def load_npz(path: Path, expected: dict[str, tuple[int | None, ...]] | None = None,
             max_bytes: int = MAX_ARRAY_BYTES) -> dict[str, np.ndarray]:  # fmt: skip
    """Every array of an ``.npz`` file, headers checked first; object arrays (pickles) are refused.

    Args:
        path: the file.
        expected: shapes of keys the reader needs (None entries: any size); others any shape.
        max_bytes: the largest array accepted.
    """
    path = _regular(Path(path))
    for key, (shape, dtype) in npz_headers(path, max_bytes).items():
        if expected and key in expected:
            check_declared(f"{path} key '{key}'", shape, dtype, math.prod(shape) * dtype.itemsize, max_bytes, expected[key])
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: np.asarray(data[k]) for k in data.files}
    except Exception as exc:  # zip errors and refused object arrays alike mean an unusable file
        raise AvatarkitError(f"{path}: cannot be read as npz ({type(exc).__name__}: {exc})") from exc


def save_pickled_npy(path: Path, obj: Any) -> None:
    """Writes ``obj`` (a dict of arrays) as numpy does for ``np.save(path, obj)``: a pickled 0-d array."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.save(path, np.array(obj, dtype=object), allow_pickle=True)
