"""Synthetic avatar-like scenes for the rasterizer benchmark.

N Gaussians on the surface of a body-sized ellipsoid (0.35 × 0.9 × 0.25 m) seen from
3 m, the body filling about 80 % of the image height. Scales shrink like N^-1/2, as
they do when a fixed surface is covered by more Gaussians, so every (N, resolution)
pair of the benchmark has a similar screen-space footprint per Gaussian.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def avatar_scene(n: int, res: int, seed: int = 0, dtype: torch.dtype = torch.float32) -> dict[str, Tensor | int]:
    """Keyword arguments for ``rasterize`` (one camera, RGB, black background).

    Args:
        n: number of Gaussians.
        res: image width and height in pixels.
        seed: random seed.
        dtype: float type of every tensor.
    """
    g = torch.Generator().manual_seed(seed)
    axes = torch.tensor([0.35, 0.9, 0.25], dtype=torch.float64)
    dirs = torch.randn(n, 3, generator=g, dtype=torch.float64)
    means = dirs / dirs.norm(dim=-1, keepdim=True) * axes  # on the ellipsoid surface
    area = 4 * math.pi * ((0.35 * 0.9) ** 1.6 + (0.35 * 0.25) ** 1.6 + (0.9 * 0.25) ** 1.6) ** (1 / 1.6) / 3 ** (1 / 1.6)
    spacing = math.sqrt(area / n)
    scales = spacing * 0.6 * torch.exp(0.4 * torch.randn(n, 3, generator=g, dtype=torch.float64))
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    opacities = 0.2 + 0.8 * torch.rand(n, generator=g, dtype=torch.float64)
    colors = torch.rand(n, 3, generator=g, dtype=torch.float64)
    viewmat = torch.eye(4, dtype=torch.float64)
    viewmat[2, 3] = 3.0  # body centre 3 m in front of the camera
    f = 0.8 * res * 3.0 / (2 * 0.9)
    K = torch.tensor([[f, 0, res / 2], [0, f, res / 2], [0, 0, 1]], dtype=torch.float64)
    out = dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors,
               viewmats=viewmat[None], Ks=K[None])  # fmt: skip
    scene: dict[str, Tensor | int] = {k: v.to(dtype) for k, v in out.items()}
    scene.update(width=res, height=res)
    return scene
