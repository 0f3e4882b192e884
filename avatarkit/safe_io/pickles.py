"""Reading and writing SMPL/FLAME pickles without chumpy and without running code.

Official model pickles are Python-2 pickles of dicts holding numpy arrays, a scipy sparse
``J_regressor`` and chumpy ``Ch`` objects (the array sits in their state under ``x``).
Unpickling resolves every class through ``find_class``; here that admits only the numpy,
scipy and chumpy names such files contain, maps chumpy to data-only stand-ins, and
refuses everything else before it can be called, so a crafted file cannot run code.
"""

from __future__ import annotations

import io
import pickle
import pickletools
import struct
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse

from avatarkit.errors import AvatarkitError

try:  # numpy >= 2 moved the module; files name the old one
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray  # type: ignore[no-redef]
    from numpy.core import numeric as _numeric  # type: ignore[no-redef]


class ChumpyData:
    """Data-only stand-in for every chumpy class: keeps the pickled state, runs nothing."""

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def value(self) -> Any:
        """The array a leaf chumpy object holds, or None for a computed expression."""
        state = self.state if isinstance(getattr(self, "state", None), dict) else {}
        return state.get("x")


class Ch(ChumpyData):
    """What the writer pickles in place of ``chumpy.ch.Ch``: an array under ``x``."""

    def __init__(self, x: np.ndarray):
        self.x = x

    def __getstate__(self) -> dict[str, Any]:
        # The bookkeeping entries a pickled chumpy leaf carries next to its array.
        return {"x": self.x, "_dirty_vars": set(), "_itr": None, "_depends_on_deps": {},
                "_make_dense": False, "_make_sparse": False}  # fmt: skip


_NUMPY_NAMES = {
    ("numpy.core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy.core.multiarray", "scalar"): _multiarray.scalar,
    ("numpy._core.multiarray", "scalar"): _multiarray.scalar,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    # Protocol 5 pickles an array's bytes as a buffer that ``_frombuffer`` views (no copy).
    ("numpy.core.numeric", "_frombuffer"): _numeric._frombuffer,
    ("numpy._core.numeric", "_frombuffer"): _numeric._frombuffer,
}
#: Python 3 writes ``bytes`` at protocols 0-2 as ``_codecs.encode(text, "latin1")``.
_LATIN1 = {"latin1", "latin-1", "iso-8859-1", "iso8859-1", "l1"}
_SPARSE_MODULES = ("scipy.sparse.csc", "scipy.sparse._csc", "scipy.sparse.csr", "scipy.sparse._csr",
                   "scipy.sparse.coo", "scipy.sparse._coo", "scipy.sparse._arrays")  # fmt: skip
_SPARSE_NAMES = {"csc_matrix", "csr_matrix", "coo_matrix", "csc_array", "csr_array", "coo_array"}
# Python 2 pickles name builtins and copyreg by their old module names. chumpy's state
# holds a set (``_dirty_vars``), which pickles as a call of ``set`` on a list.
_PLAIN_NAMES = {
    ("copy_reg", "_reconstructor"), ("copyreg", "_reconstructor"),
    ("__builtin__", "object"), ("builtins", "object"),
    ("__builtin__", "set"), ("builtins", "set"), ("__builtin__", "frozenset"), ("builtins", "frozenset"),
}  # fmt: skip


class SafeUnpickler(pickle.Unpickler):
    """An unpickler that resolves only the classes SMPL/FLAME model files need.

    Args:
        file: the open binary file.
        path: the file's path, for messages.
    """

    def __init__(self, file: Any, path: Path):
        super().__init__(file, encoding="latin1")
        self.path = path

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _NUMPY_NAMES:
            return _NUMPY_NAMES[(module, name)]
        if module in _SPARSE_MODULES and name in _SPARSE_NAMES:
            return getattr(scipy.sparse, name)
        if (module, name) in _PLAIN_NAMES:
            return super().find_class(module, name)
        if (module, name) == ("_codecs", "encode"):
            return self._latin1_bytes
        if module == "chumpy" or module.startswith("chumpy."):
            return ChumpyData
        raise AvatarkitError(
            f"{self.path}: refused to load class {module}.{name}: model pickles may only hold "
            "numpy arrays, scipy sparse matrices and chumpy arrays"
        )


    def _latin1_bytes(self, text: Any, encoding: Any = "utf-8", errors: Any = "strict") -> bytes:
        """``_codecs.encode`` as the pickler calls it for bytes: text to latin-1, nothing else."""
        if not isinstance(text, str) or not isinstance(encoding, str) or encoding.lower() not in _LATIN1:
            raise AvatarkitError(f"{self.path}: refused _codecs.encode({type(text).__name__}, {encoding!r}): "
                                 "model pickles encode bytes as latin-1 text only")  # fmt: skip
        return text.encode("latin1")


def checked_stream(f: Any, path: Path) -> io.BytesIO:
    """The rest of ``f`` in memory, once every length its pickle opcodes declare is found
    to fit the bytes that follow.

    The C unpickler allocates a declared length before reading it (a 20-byte pickle
    declaring 10^15 bytes raised a bare MemoryError), and a buffered file's ``read(n)``
    allocates ``n``; pickletools' reader, over the bytes in memory, allocates nothing it
    has not read. The file's own size bounds what is read.
    """
    stream = io.BytesIO(f.read())
    try:
        for _ in pickletools.genops(stream):
            pass
    except ValueError as exc:
        raise AvatarkitError(f"{path}: not a whole pickle ({exc}); truncated or damaged") from None
    stream.seek(0)
    return stream


def load_pickle(path: Path) -> dict[str, Any]:
    """Safely loads a model pickle into plain numpy arrays and scipy sparse matrices.

    Args:
        path: the ``.pkl`` file.

    Returns:
        The file's dict, chumpy objects replaced by the arrays they hold.
    """
    with open(path, "rb") as f:
        try:
            data = SafeUnpickler(checked_stream(f, path), path).load()
        except AvatarkitError:
            raise
        except Exception as exc:
            raise AvatarkitError(f"{path}: not a readable model pickle ({type(exc).__name__}: {exc})") from exc
    if not isinstance(data, dict):
        raise AvatarkitError(f"{path}: expected a pickled dict of arrays, found {type(data).__name__}")
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, ChumpyData):
            value = value.value()
            if value is None:
                raise AvatarkitError(f"{path}: key '{key}' is a chumpy expression without a stored array")
        if scipy.sparse.issparse(value):
            value = checked_sparse(value, f"{path}: key '{key}'")
        out[key] = value
    return out


def checked_sparse(value: Any, where: str) -> Any:
    """The unpickled sparse matrix ``value`` rebuilt from its parts, once they are checked.

    Unpickling sets a matrix's fields as the file declares them, unchecked, and scipy's
    conversions index memory with them: an index past the shape crashed the process in
    ``toarray()``. Here the shape must be two non-negative integers, the parts 1-D number
    arrays, and the indices within the shape (scipy's full format check).

    Args:
        value: a csc/csr/coo matrix or array as the unpickler built it.
        where: the file and key, for messages.
    """
    state = vars(value)
    shape = state.get("_shape")
    if not (isinstance(shape, tuple) and len(shape) == 2 and all(isinstance(n, (int, np.integer)) and n >= 0 for n in shape)):
        raise AvatarkitError(f"{where}: a sparse matrix's shape must be two non-negative integers, found {shape!r}")
    coo = value.format == "coo"
    if coo and "coords" in state:  # scipy >= 1.13 keeps (row, col) as one tuple
        state = {**state, "row": state["coords"][0], "col": state["coords"][1]}
    names = ("data", "row", "col") if coo else ("data", "indices", "indptr")
    parts = [state.get(name) for name in names]
    for name, part in zip(names, parts):
        kinds = "fiu" if name == "data" else "iu"
        if not isinstance(part, np.ndarray) or part.ndim != 1 or part.dtype.kind not in kinds:
            found = f"{part.dtype} {list(part.shape)}" if isinstance(part, np.ndarray) else type(part).__name__
            raise AvatarkitError(f"{where}: sparse part '{name}' must be a 1-D array of numbers, found {found}")
    try:
        if coo:
            return type(value)((parts[0], (parts[1], parts[2])), shape=shape)
        rebuilt = type(value)(tuple(parts), shape=shape)
        rebuilt.check_format(full_check=True)
        return rebuilt
    except (ValueError, TypeError, IndexError) as exc:
        raise AvatarkitError(f"{where}: inconsistent sparse matrix ({exc})") from None


class _LegacyPickler(pickle._Pickler):  # type: ignore[name-defined]
    """Pickles like Python 2 did: old module names, byte and text strings as ``str``."""

    _LEGACY = {
        Ch: ("chumpy.ch", "Ch"),
        _multiarray._reconstruct: ("numpy.core.multiarray", "_reconstruct"),
        scipy.sparse.csc_matrix: ("scipy.sparse.csc", "csc_matrix"),
    }
    dispatch = dict(pickle._Pickler.dispatch)  # type: ignore[attr-defined]

    def save_global(self, obj: Any, name: Any = None) -> None:
        legacy = self._LEGACY.get(obj)
        if legacy is None:
            super().save_global(obj, name)
            return
        module, qualname = legacy
        self.write(pickle.GLOBAL + f"{module}\n{qualname}\n".encode("ascii"))
        self.memoize(obj)

    def save_py2_str(self, obj: bytes | str) -> None:
        if isinstance(obj, str) and not obj.isascii():
            super().save_str(obj)
            return
        data = obj if isinstance(obj, bytes) else obj.encode("ascii")
        if len(data) < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([len(data)]) + data)
        else:
            self.write(pickle.BINSTRING + struct.pack("<i", len(data)) + data)
        self.memoize(obj)

    dispatch[bytes] = save_py2_str
    dispatch[str] = save_py2_str


def dump_pickle(data: dict[str, Any], path: Path) -> None:
    """Writes ``data`` as a protocol-2 pickle with official-file class names.

    Args:
        data: arrays, sparse matrices and ``Ch`` objects by key.
        path: destination.
    """
    buffer = io.BytesIO()
    _LegacyPickler(buffer, protocol=2).dump(data)
    Path(path).write_bytes(buffer.getvalue())
