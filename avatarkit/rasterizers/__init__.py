"""Differentiable Gaussian rasterizers behind one gsplat-compatible ``rasterize`` call.

Backends: ``torch`` (readable PyTorch reference), ``cpu`` (numba, the default without
CUDA) and ``gsplat`` (CUDA, optional extra ``avatarkit[cuda]``).
"""

from avatarkit.rasterizers import cpu_backend, gsplat_backend, torch_backend  # noqa: F401  (they register)
from avatarkit.rasterizers.base import RASTERIZERS, RasterInputs, Rasterizer, RasterSettings, RenderMeta, RenderOutput, default_backend, rasterize

__all__ = ["RASTERIZERS", "RasterInputs", "Rasterizer", "RasterSettings", "RenderMeta", "RenderOutput", "default_backend", "rasterize"]
