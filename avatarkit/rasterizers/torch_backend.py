"""Pure-PyTorch pixel stage: readable, runs anywhere, differentiated by autograd.

Each tile's depth-sorted Gaussian list is walked in blocks of ``Config.block`` Gaussians.
Inside a block the transmittance of all 256 pixels is one ``cumprod``; between blocks
it is carried over. A block only gathers the tiles that still have Gaussians left and
a pixel still blending, so no tile is padded beyond its own list plus one block.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from avatarkit.rasterizers.base import RASTERIZERS, TwoStageRasterizer
from avatarkit.rasterizers.binning import TileBins, bin_gaussians, tile_grid
from avatarkit.rasterizers.projection import ALPHA_MIN, Projection

#: Largest alpha one Gaussian may have, so transmittance never hits zero (3DGS).
ALPHA_MAX = 0.99
#: A pixel stops blending once its transmittance would fall below this (3DGS).
T_MIN = 1e-4


@RASTERIZERS.register("torch")
class TorchRasterizer(TwoStageRasterizer):
    """Tile-binned reference rasterizer in plain PyTorch (CPU or GPU, any float dtype)."""

    @dataclass(frozen=True)
    class Config:
        #: Gaussians per tile composited in one vectorised step; trades memory for speed.
        block: int = 64
        #: Side of the tiles composited (``tile_size`` still sets the bins in ``meta``).
        #: Smaller tiles evaluate fewer pixels outside each Gaussian's screen box.
        composite_tile: int = 4

    def rasterize_to_pixels(
        self, proj: Projection, colors: Tensor, backgrounds: Optional[Tensor], width: int, height: int, tile_size: int
    ) -> tuple[Tensor, Tensor, TileBins]:
        bins = bin_gaussians(proj.means2d, proj.radii, proj.depths, width, height, tile_size)
        side = min(tile_size, self.config.composite_tile)
        fine = bins if side == tile_size else bin_gaussians(proj.means2d, proj.radii, proj.depths, width, height, side)
        render, alphas = composite_tiles(
            proj.means2d, proj.conics, colors, proj.opacities, backgrounds, fine, width, height, side, self.config.block
        )
        return render, alphas, bins


def tile_pixels(tile_width: int, tile_height: int, tile_size: int, like: Tensor) -> Tensor:
    """Pixel centres of every tile of one image, tile-major.

    Returns:
        Centres (x, y). [TH * TW, tile_size², 2]
    """
    r = torch.arange(tile_size, dtype=like.dtype, device=like.device) + 0.5
    py, px = torch.meshgrid(r, r, indexing="ij")  # [ts, ts]
    local = torch.stack([px, py], -1).reshape(1, -1, 2)  # [1, P, 2]
    ty, tx = torch.meshgrid(torch.arange(tile_height, device=like.device), torch.arange(tile_width, device=like.device),
                            indexing="ij")
    origin = torch.stack([tx, ty], -1).reshape(-1, 1, 2).to(like) * tile_size  # [TH*TW, 1, 2]
    return origin + local


def blend_block(
    pix: Tensor, mean: Tensor, conic: Tensor, opac: Tensor, valid: Tensor, T: Tensor, done: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Composites one block of depth-sorted Gaussians onto their tiles' pixels.

    Args:
        pix: pixel centres. [A, P, 2]
        mean: block Gaussians' centres. [A, B, 2]
        conic: their conics (a, b, c). [A, B, 3]
        opac: their opacities. [A, B]
        valid: False for padding past the end of a tile's list. [A, B]
        T: transmittance in front of the block. [A, P]
        done: pixels that stopped blending already. [A, P]

    Returns:
        Blend weights [A, B, P], transmittance behind the block [A, P], updated ``done`` [A, P].
    """
    dx = pix[:, None, :, 0] - mean[:, :, 0, None]  # [A, B, P]
    dy = pix[:, None, :, 1] - mean[:, :, 1, None]  # [A, B, P]
    a, b, c = (conic[..., i, None] for i in range(3))  # [A, B, 1] each
    sigma = dx * (0.5 * a * dx + b * dy) + (0.5 * c) * dy * dy  # [A, B, P]
    # Clamping σ at 0 first keeps exp finite, so masked entries get a zero, not NaN, gradient.
    alpha = torch.clamp(opac[..., None] * torch.exp(-sigma.clamp_min(0)), max=ALPHA_MAX)  # [A, B, P]
    used = valid[..., None] & (sigma >= 0) & (alpha >= ALPHA_MIN)
    alpha = torch.where(used, alpha, torch.zeros_like(alpha))
    # Running products with T prepended give, in one pass, the transmittance in front
    # of (T_run[:, :-1]) and behind (T_run[:, 1:]) each Gaussian, in loop order.
    T_run = torch.cumprod(torch.cat([T[:, None, :], 1 - alpha], 1), 1)  # [A, B + 1, P]
    keep = (T_run[:, 1:] >= T_MIN) & ~done[:, None, :]  # [A, B, P]
    weights = alpha * T_run[:, :-1] * keep
    # T_run never rises, so the kept Gaussians are a prefix and the transmittance
    # behind the block is T_run just after that prefix.
    T_out = T_run.gather(1, keep.sum(1, keepdim=True)).squeeze(1)  # [A, P]
    return weights, T_out, done | (T_run[:, -1] < T_MIN)


def composite_tiles(
    means2d: Tensor,
    conics: Tensor,
    colors: Tensor,
    opacities: Tensor,
    backgrounds: Optional[Tensor],
    bins: TileBins,
    width: int,
    height: int,
    tile_size: int,
    block: int = 64,
) -> tuple[Tensor, Tensor]:
    """Front-to-back alpha compositing of every tile's sorted Gaussian list.

    Args:
        means2d: pixel-space centres. [C, N, 2]
        conics: conics (a, b, c). [C, N, 3]
        colors: features. [C, N, D]
        opacities: effective opacities. [C, N]
        backgrounds: colour behind everything, or None. [C, D]
        bins: sorted tile intersections.
        width: image width in pixels.
        height: image height in pixels.
        tile_size: tile side in pixels.
        block: Gaussians per vectorised step.

    Returns:
        Colours [C, H, W, D] and alphas [C, H, W, 1].
    """
    C, N, D = colors.shape
    tw, th = tile_grid(width, height, tile_size)
    n_tiles, P = C * th * tw, tile_size * tile_size
    ids = bins.flatten_ids.long()
    starts = bins.isect_offsets.reshape(-1).long()  # [C*TH*TW]
    ends = torch.cat([starts[1:], starts.new_tensor([ids.numel()])])
    pix = tile_pixels(tw, th, tile_size, means2d).repeat(C, 1, 1)  # [C*TH*TW, P, 2]
    flat = [means2d.reshape(C * N, 2), conics.reshape(C * N, 3), colors.reshape(C * N, D), opacities.reshape(C * N, 1)]
    T = means2d.new_ones(n_tiles, P)
    done = torch.zeros(n_tiles, P, dtype=torch.bool, device=means2d.device)
    acc = means2d.new_zeros(n_tiles, P, D)
    lane = torch.arange(block, device=means2d.device)
    first = 0
    while True:
        # Tiles with Gaussians left and a pixel still blending.
        tiles = torch.nonzero((starts + first < ends) & ~done.all(1))[:, 0]  # [A]
        if tiles.numel() == 0:
            break
        slot = starts[tiles, None] + first + lane  # [A, B]
        valid = slot < ends[tiles, None]
        gid = ids[slot.clamp(max=ids.numel() - 1)]  # [A, B]
        mean, conic, color, opac = (t[gid] for t in flat)
        w, T_new, done_new = blend_block(pix[tiles], mean, conic, opac[..., 0], valid, T[tiles], done[tiles])
        acc = acc.index_add(0, tiles, torch.einsum("abp,abd->apd", w, color))
        T = T.index_copy(0, tiles, T_new)
        done = done.index_copy(0, tiles, done_new)
        first += block
    if backgrounds is not None:
        acc = acc + (T.reshape(C, th * tw, P, 1) * backgrounds[:, None, None, :]).reshape(n_tiles, P, D)
    return untile(acc, C, th, tw, tile_size, height, width), untile(1 - T[..., None], C, th, tw, tile_size, height, width)


def untile(x: Tensor, C: int, th: int, tw: int, tile_size: int, height: int, width: int) -> Tensor:
    """Tile-major pixels [C*TH*TW, ts², D] to images [C, H, W, D], cropping the ragged edge."""
    D = x.shape[-1]
    img = x.reshape(C, th, tw, tile_size, tile_size, D).permute(0, 1, 3, 2, 4, 5)
    return img.reshape(C, th * tile_size, tw * tile_size, D)[:, :height, :width]
