"""The ``gsplat`` backend: gsplat's fused CUDA rasterizer behind avatarkit's registry.

Needs a CUDA device and the optional extra ``avatarkit[cuda]``. The arguments pass
through unchanged, so images agree with the ``torch`` backend up to two documented
differences: gsplat clamps alpha at 0.999 where 3DGS (and avatarkit) clamp at 0.99,
and it takes the gradient of precomputed covariances on their upper triangle only.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from typing import Any, Callable, Optional

import torch
from torch import Tensor

from avatarkit.errors import AvatarkitError
from avatarkit.rasterizers.base import RASTERIZERS, Rasterizer, check_inputs


def load_gsplat() -> Callable[..., Any]:
    """``gsplat.rasterization``, or an AvatarkitError saying what is missing and what to use instead."""
    missing = []
    if not torch.cuda.is_available():
        missing.append("no CUDA device is visible to PyTorch")
    if importlib.util.find_spec("gsplat") is None:
        missing.append("the gsplat package is not installed (pip install 'avatarkit[cuda]')")
    if missing:
        raise AvatarkitError(
            f"rasterizer 'gsplat' is unavailable: {'; '.join(missing)}. "
            "Use a CPU backend instead: 'cpu' (numba, fast) or 'torch' (pure PyTorch reference)."
        )
    return importlib.import_module("gsplat").rasterization


@RASTERIZERS.register("gsplat")
class GsplatRasterizer(Rasterizer):
    """Thin wrapper of ``gsplat.rasterization`` (v1.4+; CUDA tensors in, CUDA tensors out)."""

    @dataclass(frozen=True)
    class Config:
        #: gsplat's packed mode: sparse per-camera lists, less memory for large scenes.
        packed: bool = False

    def __init__(self, config: Optional[Any] = None):
        super().__init__(config)
        self._rasterization = load_gsplat()

    def __call__(
        self,
        means: Tensor,
        quats: Optional[Tensor],
        scales: Optional[Tensor],
        opacities: Tensor,
        colors: Tensor,
        viewmats: Tensor,
        Ks: Tensor,
        width: int,
        height: int,
        near_plane: float = 0.01,
        far_plane: float = 1e10,
        eps2d: float = 0.3,
        sh_degree: Optional[int] = None,
        backgrounds: Optional[Tensor] = None,
        render_mode: str = "RGB",
        rasterize_mode: str = "classic",
        covars: Optional[Tensor] = None,
        tile_size: int = 16,
    ) -> tuple[Tensor, Tensor, dict[str, Any]]:
        """Renders C images; see :func:`avatarkit.rasterizers.rasterize` for the arguments."""
        check_inputs(means, quats, scales, opacities, viewmats, Ks, render_mode, rasterize_mode, covars)
        if not means.is_cuda:
            raise AvatarkitError("rasterizer 'gsplat' takes CUDA tensors; move the inputs with .cuda() or use 'cpu'")
        if covars is not None:
            quats = scales = None  # gsplat reads covars only when these are absent
        return self._rasterization(
            means=means, quats=quats, scales=scales, opacities=opacities, colors=colors,
            viewmats=viewmats, Ks=Ks, width=width, height=height, near_plane=near_plane,
            far_plane=far_plane, eps2d=eps2d, sh_degree=sh_degree, backgrounds=backgrounds,
            render_mode=render_mode, rasterize_mode=rasterize_mode, covars=covars,
            tile_size=tile_size, packed=self.config.packed,
        )  # fmt: skip
