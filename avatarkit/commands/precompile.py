"""``python -m avatarkit.commands.precompile``: compiles the cpu kernels now: the rasterizer's, the
training loss's (L1 + SSIM) and GART's voxel lookup.

``tools/install.sh`` runs it, so that the first training step of a new checkout does not
wait for numba (see :mod:`avatarkit.rasterizers.kernel_cache`). It sits with the commands
because it spans layers: the loss's kernels live in the engine and the voxel lookup's in the
deformers, which the rasterizer package does not import.
"""

from __future__ import annotations

import sys

import numba

import avatarkit.deformers.voxel_kernel  # noqa: F401  (registers GART's voxel lookup)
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
