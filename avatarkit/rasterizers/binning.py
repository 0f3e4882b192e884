"""Tile binning in PyTorch: which Gaussians touch which 16×16 tile, front to back.

The layout is gsplat's: ``isect_ids`` are int64 keys ``(image tile) << 32 | depth bits``
sorted ascending, ``flatten_ids`` index the flattened [C * N] Gaussians in that order,
and ``isect_offsets[c, ty, tx]`` is where each tile's run starts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class TileBins:
    """Gaussian-tile intersections sorted by (camera, tile, depth).

    Attributes:
        tiles_per_gauss: tiles each Gaussian's screen box touches. [C, N] int32
        isect_ids: sort keys, (camera · tiles + tile) << 32 | float32 depth bits. [M] int64
        flatten_ids: index into the flattened [C * N] Gaussians. [M] int32
        isect_offsets: start of each tile's run in the sorted list. [C, TH, TW] int32
    """

    tiles_per_gauss: Tensor
    isect_ids: Tensor
    flatten_ids: Tensor
    isect_offsets: Tensor


def tile_grid(width: int, height: int, tile_size: int) -> tuple[int, int]:
    """Tiles across and down: ``(tile_width, tile_height)``."""
    return math.ceil(width / tile_size), math.ceil(height / tile_size)


def tile_ranges(means2d: Tensor, radii: Tensor, tile_size: int, tile_width: int, tile_height: int) -> Tensor:
    """Tile rectangle each screen box covers, as [x0, y0, x1, y1) in tile units.

    Args:
        means2d: pixel-space centres. [..., 2]
        radii: box half extents, 0 where culled. [..., 2]
        tile_size: tile side in pixels.
        tile_width: tiles across the image.
        tile_height: tiles down the image.

    Returns:
        Rectangles, empty where culled. [..., 4] int64
    """
    r = radii.to(means2d.dtype)
    lo = torch.floor((means2d - r) / tile_size)  # [..., 2]
    hi = torch.ceil((means2d + r) / tile_size)  # [..., 2]
    limit = torch.tensor([tile_width, tile_height], device=means2d.device, dtype=means2d.dtype)
    lo = torch.minimum(lo.clamp_min(0), limit)
    hi = torch.minimum(hi.clamp_min(0), limit)
    culled = (radii <= 0).all(-1, keepdim=True)
    hi = torch.where(culled, lo, hi)
    return torch.cat([lo, hi], -1).long()


@torch.no_grad()
def bin_gaussians(means2d: Tensor, radii: Tensor, depths: Tensor, width: int, height: int, tile_size: int) -> TileBins:
    """Lists every (tile, Gaussian) pair, sorted per tile by depth.

    Args:
        means2d: pixel-space centres. [C, N, 2]
        radii: box half extents, 0 where culled. [C, N, 2]
        depths: camera-space z. [C, N]
        width: image width in pixels.
        height: image height in pixels.
        tile_size: tile side in pixels.

    Returns:
        The sorted intersections.
    """
    C, N = depths.shape
    tw, th = tile_grid(width, height, tile_size)
    rect = tile_ranges(means2d.detach(), radii, tile_size, tw, th).reshape(C * N, 4)  # [C*N, 4]
    box_w = rect[:, 2] - rect[:, 0]  # [C*N]
    counts = box_w * (rect[:, 3] - rect[:, 1])  # [C*N]
    gauss = torch.repeat_interleave(torch.arange(C * N, device=depths.device), counts)  # [M]
    first = torch.cumsum(counts, 0) - counts  # [C*N]
    local = torch.arange(gauss.numel(), device=depths.device) - first[gauss]  # [M]
    bw = box_w[gauss]
    tx = rect[gauss, 0] + local % bw
    ty = rect[gauss, 1] + torch.div(local, bw, rounding_mode="floor")
    tile = (gauss // max(N, 1)) * (tw * th) + ty * tw + tx  # [M]
    # Depths of listed Gaussians are positive, so their float32 bits sort like the values.
    bits = depths.detach().float().reshape(-1).view(torch.int32).long()[gauss]  # [M]
    keys = (tile << 32) | bits
    keys, order = torch.sort(keys, stable=True)
    offsets = torch.searchsorted(keys >> 32, torch.arange(C * th * tw, device=depths.device))  # [C*TH*TW]
    return TileBins(
        tiles_per_gauss=counts.reshape(C, N).int(),
        isect_ids=keys,
        flatten_ids=gauss[order].int(),
        isect_offsets=offsets.reshape(C, th, tw).int(),
    )
