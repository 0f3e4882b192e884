"""``python -m avatarkit.commands.precompile``: compiles the cpu kernels now: the rasterizer's, the
training loss's (L1 + SSIM) and GART's voxel lookup.

``tools/install.sh`` runs it, so that the first training step of a new checkout does not
wait for numba (see :mod:`avatarkit.numba_runtime.cache`). It sits with the commands
because it spans rooms: each kernel module registers itself with the numba runtime when
imported, and only the commands import all three.
"""

from __future__ import annotations

import sys

import numba

import avatarkit.deformers.voxel_kernel  # noqa: F401  (registers GART's voxel lookup)
import avatarkit.engine.ssim_kernel  # noqa: F401  (registers the training loss's kernels)
import avatarkit.rasterizers.cpu_backend  # noqa: F401  (registers the rasterizer's kernels)
from avatarkit.numba_runtime import cache as kernel_cache


def main() -> None:
    was_cold = kernel_cache.cold()
    kernel_cache.announce()  # says "compiling" when they are; then silent for this process
    seconds = kernel_cache.compile_all()
    state = "compiled" if was_cold else "loaded from the cache"
    print(f"avatarkit: cpu kernels {state} in {seconds:.1f} s ({numba.config.CACHE_DIR})", file=sys.stderr)


if __name__ == "__main__":
    main()
