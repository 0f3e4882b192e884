"""The ``cpu`` backend, default without CUDA: numba pixel stage with a hand-written backward.

The projection stays in PyTorch (shared with every backend); binning, compositing and
its gradient run in the kernels of ``cpu_kernels``. Inputs on another device are
rendered on the CPU and the results moved back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numba
import numpy as np
import torch
from torch import Tensor

from avatarkit.errors import AvatarkitError
from avatarkit.rasterizers import cpu_kernels as K
from avatarkit.rasterizers.base import RASTERIZERS, TwoStageRasterizer
from avatarkit.rasterizers.binning import TileBins, tile_grid
from avatarkit.rasterizers.projection import Projection


@dataclass
class Plan:
    """Tile bins as numpy arrays, shared by the forward and backward kernels."""

    width: int
    height: int
    tile_size: int
    tile_width: int
    tile_height: int
    radii: np.ndarray  # [C*N, 2] int32
    offsets: np.ndarray  # [C*TH*TW + 1] int64
    flat_ids: np.ndarray  # [M] int32


@RASTERIZERS.register("cpu")
class CpuRasterizer(TwoStageRasterizer):
    """numba rasterizer for CPUs: tile-parallel, vectorised over tile rows, float32 or float64."""

    @dataclass(frozen=True)
    class Config:
        pass

    def rasterize_to_pixels(
        self, proj: Projection, colors: Tensor, backgrounds: Optional[Tensor], width: int, height: int, tile_size: int
    ) -> tuple[Tensor, Tensor, TileBins]:
        if not 1 <= tile_size <= K.MAX_TILE:
            raise AvatarkitError(f"rasterizer 'cpu' takes tile_size 1..{K.MAX_TILE}, got {tile_size}")
        plan, bins = bin_tiles(proj, width, height, tile_size)
        dtype = torch.float64 if proj.means2d.dtype == torch.float64 else torch.float32
        if backgrounds is None:
            backgrounds = torch.zeros(colors.shape[0], colors.shape[2], dtype=dtype)
        render, alphas = PixelStage.apply(proj.means2d, proj.conics, colors, proj.opacities, backgrounds, plan)
        return render, alphas, bins


def bin_tiles(proj: Projection, width: int, height: int, tile_size: int) -> tuple[Plan, TileBins]:
    """Sorted tile intersections, as kernel arrays and as gsplat-style meta tensors."""
    C, N = proj.depths.shape
    tw, th = tile_grid(width, height, tile_size)
    dtype = np.float64 if proj.means2d.dtype == torch.float64 else np.float32
    means2d = np.ascontiguousarray(proj.means2d.detach().cpu().reshape(C * N, 2).numpy(), dtype)
    radii = np.ascontiguousarray(proj.radii.cpu().reshape(C * N, 2).numpy())
    depths = proj.depths.detach().cpu().reshape(C * N).float().numpy()
    rects = np.empty((C * N, 4), np.int32)
    counts = K.tile_rects(means2d, radii, tile_size, tw, th, rects)  # [C*N]
    depth_bits = depths.view(np.int32).astype(np.int64)  # positive floats: bits sort like values
    listed = np.flatnonzero(counts)
    # Visiting Gaussians nearest first makes the counting sort leave every tile front to
    # back. Sorting (depth bits, index) keys breaks ties by index, as the torch binning
    # does, and an int64 sort is several times faster than numpy's stable argsort.
    order = np.sort((depth_bits[listed] << 32) | listed) & 0xFFFFFFFF  # [V]
    offsets = K.count_bins(rects, max(N, 1), tw, th, C)
    flat_ids, isect_ids = K.fill_bins(rects, order, depth_bits, offsets, max(N, 1), tw, th)
    device = proj.depths.device
    bins = TileBins(
        tiles_per_gauss=torch.from_numpy(counts.astype(np.int32)).reshape(C, N).to(device),
        isect_ids=torch.from_numpy(isect_ids).to(device),
        flatten_ids=torch.from_numpy(flat_ids).to(device),
        isect_offsets=torch.from_numpy(offsets[:-1].astype(np.int32)).reshape(C, th, tw).to(device),
    )
    return Plan(width, height, tile_size, tw, th, radii, offsets, flat_ids), bins


def as_array(t: Tensor, dtype: torch.dtype) -> np.ndarray:
    """A contiguous CPU numpy view (copy only where needed) of ``t`` in ``dtype``."""
    return t.detach().to(device="cpu", dtype=dtype).contiguous().numpy()


def pack_gaussians(means2d: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor, plan: Plan, dtype) -> np.ndarray:
    """One row per Gaussian with everything the pixel kernels read (columns ``K.G_*``).

    Returns:
        Packed rows, padded to a multiple of 16 columns (a 64-byte line in float32). [C*N, K]
    """
    C, N, D = colors.shape
    width = -(-(K.G_COLOR + D) // 16) * 16
    pack = np.zeros((C * N, width), np.float64 if dtype == torch.float64 else np.float32)
    pack[:, K.G_MX : K.G_MY + 1] = as_array(means2d.reshape(C * N, 2), dtype)
    pack[:, K.G_A : K.G_C + 1] = as_array(conics.reshape(C * N, 3), dtype)
    pack[:, K.G_O] = as_array(opacities.reshape(C * N), dtype)
    pack[:, K.G_RY] = plan.radii[:, 1]
    pack[:, K.G_COLOR : K.G_COLOR + D] = as_array(colors.reshape(C * N, D), dtype)
    return pack


def forward_kernels(pack: np.ndarray, bg: np.ndarray, plan: Plan) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Runs the forward kernel on every tile.

    Returns:
        Colours [C, H, W, D], final transmittance [C, H, W], last blended rank + 1 per pixel
        [C, H, W] int32, and the deepest such rank per tile [C*TH*TW].
    """
    C, D = bg.shape
    out_color = np.empty((C, plan.height, plan.width, D), pack.dtype)
    out_T = np.empty((C, plan.height, plan.width), pack.dtype)
    out_last = np.empty((C, plan.height, plan.width), np.int32)
    work, starts = K.schedule(np.diff(plan.offsets), numba.get_num_threads())
    deepest = K.rasterize_forward(
        pack, plan.offsets, plan.flat_ids, bg, plan.width, plan.height, plan.tile_size, plan.tile_width,
        plan.tile_height, work, starts, out_color, out_T, out_last,
    )  # fmt: skip
    return out_color, out_T, out_last, deepest


class PixelStage(torch.autograd.Function):
    """Compositing of projected Gaussians with the numba kernels, forward and backward."""

    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, backgrounds, plan: Plan):
        dtype = torch.float64 if means2d.dtype == torch.float64 else torch.float32
        pack = pack_gaussians(means2d, conics, colors, opacities, plan, dtype)
        bg = as_array(backgrounds, dtype)
        out_color, out_T, out_last, deepest = forward_kernels(pack, bg, plan)
        T = torch.from_numpy(out_T)
        ctx.plan, ctx.pack, ctx.bg, ctx.last, ctx.deepest = plan, pack, bg, out_last, deepest
        ctx.shapes = [(t.shape, t.device, t.dtype) for t in (means2d, conics, colors, opacities, backgrounds)]
        ctx.save_for_backward(T)
        device, out_dtype = means2d.device, means2d.dtype
        render = torch.from_numpy(out_color).to(device=device, dtype=out_dtype)
        return render, (1 - T[..., None]).to(device=device, dtype=out_dtype)

    @staticmethod
    def backward(ctx, g_render, g_alphas):
        (T,) = ctx.saved_tensors
        plan, pack = ctx.plan, ctx.pack
        work, starts = K.schedule(ctx.deepest, numba.get_num_threads())
        g_color = as_array(g_render, T.dtype)
        buf = K.rasterize_backward(
            pack, plan.offsets, plan.flat_ids, ctx.bg, plan.width, plan.height, plan.tile_size, plan.tile_width,
            plan.tile_height, work, starts, g_color, as_array(g_alphas[..., 0], T.dtype), T.numpy(), ctx.last,
        )  # fmt: skip
        grads = torch.from_numpy(K.gather_grads(buf, plan.flat_ids, pack.shape[0]))  # [C*N, 6 + D]
        g_bg = (torch.from_numpy(g_color) * T[..., None]).sum((1, 2))  # [C, D]
        parts = (grads[:, 0:2], grads[:, 2:5], grads[:, 6:], grads[:, 5], g_bg)
        out = [g.reshape(shape).to(device=device, dtype=dtype) for g, (shape, device, dtype) in zip(parts, ctx.shapes)]
        return (*out, None)
