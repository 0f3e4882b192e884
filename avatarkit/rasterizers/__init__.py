"""Differentiable Gaussian rasterizers behind one gsplat-compatible ``rasterize`` call.

Backends: ``torch`` (readable PyTorch reference, any device), ``cpu`` (numba, CPU tensors),
``gsplat`` (CUDA, optional extra ``avatarkit[cuda]``) and ``auto`` (the default: the fastest of
them for the device of the Gaussians it is given).
"""

from avatarkit.rasterizers import auto_backend, cpu_backend, gsplat_backend, torch_backend  # noqa: F401  (they register)
from avatarkit.rasterizers.auto_backend import backend_for
from avatarkit.rasterizers.base import RASTERIZERS, RasterInputs, Rasterizer, RasterSettings, RenderMeta, RenderOutput, rasterize

__all__ = ["RASTERIZERS", "RasterInputs", "Rasterizer", "RasterSettings", "RenderMeta", "RenderOutput", "backend_for", "rasterize"]
