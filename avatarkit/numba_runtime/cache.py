"""The kernel modules' compiled code: say so before compiling it, or compile it ahead of use.

numba compiles a kernel on its first call and keeps the machine code in the JIT cache
(``$AVATARKIT_CACHE/numba``), keyed by the source file's path and modification time: a
new checkout compiles once, which takes about a minute on two cores. ``announce`` prints
one line before that happens, so a run does not sit silently at step 0, and
``python -m avatarkit.commands.precompile`` (run by ``tools/install.sh``) compiles
every variant that training, evaluation and rendering call, ahead of their first run.
Each kernel module (the rasterizer's, the training loss's L1 + SSIM, GART's voxel lookup)
``register``\\ s here with a warm-up that calls those variants: they import this module,
never the other way round.
"""

from __future__ import annotations

import sys
import threading
import time
from types import ModuleType
from typing import Callable

import numba
from numba.core.registry import CPUDispatcher

_announced = threading.Event()
#: What the kernels are for, by name: (the modules holding them, a function that calls
#: every variant the commands use).
_registered: dict[str, tuple[tuple[ModuleType, ...], Callable[[], None]]] = {}


def register(what: str, modules: tuple[ModuleType, ...], warm_up: Callable[[], None]) -> None:
    """Adds kernel modules to those ``cold`` checks and ``compile_all`` compiles.

    Args:
        what: what the kernels do, in a word or two ("rasterizer"); the announcement lists it.
        modules: the modules whose ``numba.njit`` functions are the kernels.
        warm_up: calls every variant the commands use, at tiny sizes.
    """
    _registered[what] = (modules, warm_up)


def kernels() -> list[CPUDispatcher]:
    """The kernels called from Python (inlined helpers have no cache of their own)."""
    found = []
    for modules, _ in _registered.values():
        for module in modules:
            for value in vars(module).values():
                if isinstance(value, CPUDispatcher) and value.targetoptions.get("inline", "never") == "never":
                    found.append(value)
    return found


def cold() -> bool | None:
    """Whether some kernel has no machine code on disk for its current source (None: unknown).

    Reads numba's cache index, an internal of numba: where a numba release moves it,
    the answer is "unknown" and nothing is printed.
    """
    try:
        return any(not k._cache._cache_file._load_index() for k in kernels())
    except Exception:  # noqa: BLE001 (an internal moved: do not guess)
        return None


def announce() -> None:
    """Prints one line, once per process, when the kernels are about to be compiled."""
    if _announced.is_set():
        return
    _announced.set()
    if cold():
        print(f"avatarkit: compiling the cpu kernels ({', '.join(_registered)}) for this checkout "
              f"(about a minute on two cores; cached in {numba.config.CACHE_DIR})", file=sys.stderr, flush=True)  # fmt: skip


def compile_all() -> float:
    """Runs every registered module's warm-up.

    Returns:
        Seconds taken (short when every kernel was already in the cache).
    """
    start = time.perf_counter()
    for _, warm_up in _registered.values():
        warm_up()
    return time.perf_counter() - start
