"""The ``cpu`` backend's compiled kernels: say so before compiling them, or compile them ahead of use.

numba compiles a kernel on its first call and keeps the machine code in the JIT cache
(``$AVATARKIT_CACHE/numba``), keyed by the source file's path and modification time: a
new checkout compiles once, which takes about a minute on two cores. ``announce`` prints
one line before that happens, so a run does not sit silently at step 0, and
``python -m avatarkit.commands.precompile`` (run by ``tools/install.sh``) compiles
every variant that training, evaluation and rendering call, ahead of their first run.
Kernel modules outside the rasterizer (the training loss's L1 + SSIM, GART's voxel lookup)
``register`` here, so that both cover them too: they import this module, never the other
way round.
"""

from __future__ import annotations

import sys
import threading
import time
from types import ModuleType
from typing import Callable

import numba
import torch
from numba.core.registry import CPUDispatcher

from avatarkit.rasterizers import cpu_kernels, cpu_projection

_announced = threading.Event()
#: Other kernel modules by name, each with a function that calls every variant the commands use.
_registered: dict[str, tuple[ModuleType, Callable[[], None]]] = {}


def register(module: ModuleType, warm_up: Callable[[], None]) -> None:
    """Adds a module's kernels to those ``cold`` checks and ``compile_all`` compiles."""
    _registered[module.__name__] = (module, warm_up)


def kernels() -> list[CPUDispatcher]:
    """The kernels called from Python (inlined helpers have no cache of their own)."""
    found = []
    for module in (cpu_kernels, cpu_projection, *(m for m, _ in _registered.values())):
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
        print(f"avatarkit: compiling the cpu kernels (rasterizer, SSIM loss, voxel lookup) for this checkout "
              f"(about a minute on two cores; cached in {numba.config.CACHE_DIR})", file=sys.stderr, flush=True)  # fmt: skip


def compile_all() -> float:
    """Renders tiny scenes forward and backward through every path the commands use, then
    runs the registered modules' warm-ups.

    Returns:
        Seconds taken (short when every kernel was already in the cache).
    """
    from avatarkit.rasterizers.base import rasterize

    start = time.perf_counter()
    gen = torch.Generator().manual_seed(0)
    n = 64
    means = torch.randn(n, 3, generator=gen) * 0.3 + torch.tensor([0.0, 0.0, 3.0])
    quats = torch.randn(n, 4, generator=gen)
    scales = torch.rand(n, 3, generator=gen) * 0.1 + 0.02
    opacities = torch.rand(n, generator=gen)
    viewmats, Ks = torch.eye(4)[None], torch.tensor([[[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]]])
    covars = torch.diag_embed(scales**2)
    sh = torch.randn(n, 16, 3, generator=gen)
    cases = [
        dict(quats=quats, scales=scales, colors=sh, sh_degree=3, render_mode="RGB"),  # the 3DGS layout
        dict(quats=None, scales=None, covars=covars, colors=torch.rand(n, 3, generator=gen)),  # Σ = TΣTᵀ
        dict(quats=quats, scales=scales, colors=sh[:, :1].clone(), sh_degree=0, render_mode="RGB+ED"),  # render command
    ]
    # float32 only: what the commands run; the float64 variants serve gradient checks.
    for mode in ("classic", "antialiased"):
        for case in cases:
            inputs = {k: v.requires_grad_() if torch.is_tensor(v) else v for k, v in case.items()}
            render, alpha, _ = rasterize(means.requires_grad_(), opacities=opacities, viewmats=viewmats, Ks=Ks,
                                         width=32, height=32, backgrounds=torch.ones(1, 3), rasterize_mode=mode,
                                         backend="cpu", **inputs)  # fmt: skip
            (render.sum() + alpha.sum()).backward()
    for _, warm_up in _registered.values():
        warm_up()
    return time.perf_counter() - start

