"""``python -m avatarkit.rasterizers.precompile``: compiles the cpu backend's kernels now, and the
training loss's SSIM kernels.

``tools/install.sh`` runs it, so that the first training step of a new checkout does not
wait for numba (see :mod:`avatarkit.rasterizers.kernel_cache`). A command, like the
command line, so it may import the engine.
"""

from __future__ import annotations

import sys

import numba

import avatarkit.engine.ssim_kernel  # noqa: F401  (registers the training loss's kernels)
from avatarkit.rasterizers import kernel_cache


def main() -> None:
    was_cold = kernel_cache.cold()
    kernel_cache.announce()  # says "compiling" when they are; then silent for this process
    seconds = kernel_cache.compile_all()
    state = "compiled" if was_cold else "loaded from the cache"
    print(f"avatarkit: cpu kernels {state} in {seconds:.1f} s ({numba.config.CACHE_DIR})", file=sys.stderr)


if __name__ == "__main__":
    main()
