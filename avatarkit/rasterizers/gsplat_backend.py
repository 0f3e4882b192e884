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

from avatarkit.errors import AvatarkitError
from avatarkit.rasterizers.base import RASTERIZERS, RasterInputs, Rasterizer, RasterSettings, RenderMeta, RenderOutput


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

    def render(self, inputs: RasterInputs, settings: RasterSettings) -> RenderOutput:
        if not inputs.means.is_cuda:
            raise AvatarkitError("rasterizer 'gsplat' takes CUDA tensors; move the inputs with .cuda() or use 'cpu'")
        x, s = inputs, settings
        quats, scales = (None, None) if x.covars is not None else (x.quats, x.scales)  # gsplat reads covars only then
        render, alphas, meta = self._rasterization(
            means=x.means, quats=quats, scales=scales, opacities=x.opacities, colors=x.colors,
            viewmats=x.viewmats, Ks=x.Ks, width=x.width, height=x.height, near_plane=s.near_plane,
            far_plane=s.far_plane, eps2d=s.eps2d, sh_degree=x.sh_degree, backgrounds=x.backgrounds,
            render_mode=s.render_mode, rasterize_mode=s.rasterize_mode, covars=x.covars,
            tile_size=s.tile_size, packed=self.config.packed,
        )  # fmt: skip
        return RenderOutput.split(render, alphas, RenderMeta.from_gsplat(meta), s.render_mode)
