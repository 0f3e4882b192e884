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


class PixelStage(torch.autograd.Function):
    """Compositing of projected Gaussians with the numba kernels, forward and backward."""

    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, backgrounds, plan: Plan):
        C, N, D = colors.shape
        dtype = torch.float64 if means2d.dtype == torch.float64 else torch.float32
        arrays = [as_array(t.reshape(C * N, t.shape[-1]), dtype) for t in (means2d, conics, colors)]
        opac = as_array(opacities.reshape(C * N), dtype)
        bg = as_array(backgrounds, dtype)
        out_color = np.empty((C, plan.height, plan.width, D), arrays[0].dtype)
        out_T = np.empty((C, plan.height, plan.width), arrays[0].dtype)
        out_last = np.empty((C, plan.height, plan.width), np.int32)
        costs = np.diff(plan.offsets)
        work, starts = K.schedule(costs, numba.get_num_threads())
        deepest = K.rasterize_forward(
            *arrays, opac, plan.radii, plan.offsets, plan.flat_ids, bg, plan.width, plan.height,
            plan.tile_size, plan.tile_width, plan.tile_height, work, starts, out_color, out_T, out_last,
        )  # fmt: skip
        T = torch.from_numpy(out_T)
        ctx.plan, ctx.last, ctx.deepest = plan, out_last, deepest
        ctx.save_for_backward(means2d, conics, colors, opacities, backgrounds, T)
        device, out_dtype = means2d.device, means2d.dtype
        render = torch.from_numpy(out_color).to(device=device, dtype=out_dtype)
        return render, (1 - T[..., None]).to(device=device, dtype=out_dtype)

    @staticmethod
    def backward(ctx, g_render, g_alphas):
        means2d, conics, colors, opacities, backgrounds, T = ctx.saved_tensors
        plan = ctx.plan
        C, N, D = colors.shape
        dtype = T.dtype
        arrays = [as_array(t.reshape(C * N, t.shape[-1]), dtype) for t in (means2d, conics, colors)]
        work, starts = K.schedule(ctx.deepest, numba.get_num_threads())
        g_color = as_array(g_render, dtype)
        buf = K.rasterize_backward(
            *arrays, as_array(opacities.reshape(C * N), dtype), plan.radii, plan.offsets, plan.flat_ids,
            as_array(backgrounds, dtype), plan.width, plan.height, plan.tile_size, plan.tile_width,
            plan.tile_height, work, starts, g_color, as_array(g_alphas[..., 0], dtype), T.numpy(), ctx.last,
        )  # fmt: skip
        grads = torch.from_numpy(K.gather_grads(buf, plan.flat_ids, C * N, numba.get_num_threads()))  # [C*N, 6+D]
        g_bg = (torch.from_numpy(g_color) * T[..., None]).sum((1, 2))  # [C, D]

        def back(g: Tensor, like: Tensor) -> Tensor:
            return g.reshape(like.shape).to(device=like.device, dtype=like.dtype)

        return (
            back(grads[:, 0:2], means2d),
            back(grads[:, 2:5], conics),
            back(grads[:, 6:], colors),
            back(grads[:, 5], opacities),
            back(g_bg, backgrounds),
            None,
        )
