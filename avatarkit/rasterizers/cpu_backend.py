"""The ``cpu`` backend, default without CUDA: numba kernels with hand-written backward passes.

Two autograd functions do all the work, so a render is a handful of PyTorch ops:
``Project`` (``cpu_projection``: camera transform, EWA covariance, conic, screen box,
antialiasing compensation, SH colours, tile rectangles) and ``PixelStage``
(``cpu_kernels``: front-to-back compositing over depth-sorted tile lists). The 2D
means pass between them as a tensor, so ``meta["means2d"].retain_grad()`` reads their
gradient as with gsplat. Binning sits in between, without gradient. Inputs on another
device are rendered on the CPU and the results moved back.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np
import torch
from torch import Tensor

from avatarkit.errors import AvatarkitError
from avatarkit.numba_runtime import cache as kernel_cache
from avatarkit.numba_runtime.pool import run_workers, usable_cores
from avatarkit.rasterizers import cpu_kernels as K
from avatarkit.rasterizers import cpu_projection as P
from avatarkit.rasterizers.base import RASTERIZERS, RasterInputs, Rasterizer, RasterSettings, RenderOutput, build_meta
from avatarkit.rasterizers.binning import TileBins, tile_grid, tile_ranges
from avatarkit.rasterizers.projection import Projection, campos_from_viewmats
from avatarkit.stage_timer import timed

#: Below this many (camera, Gaussian) pairs or tile intersections one thread does the
#: work: waking another costs more than it saves.
MIN_PARALLEL_WORK = 4096


@dataclass
class Setup:
    """Everything about one render that is not a differentiable tensor."""

    width: int
    height: int
    near: float
    far: float
    eps2d: float
    antialiased: bool
    depth_channel: bool
    sh_degree: int  # -1: precomputed colours
    tile_size: int
    threads: int
    dtype: Any  # numpy float type of the kernels
    # Filled by Project.forward for the binning and the pixel stage:
    rects: Optional[np.ndarray] = None  # [C*N, 4] int32
    keys: Optional[np.ndarray] = None  # [C*N] int64
    pack: Optional[np.ndarray] = None  # [C*N, K]
    radii: Optional[np.ndarray] = None  # [C, N, 2] int32


@dataclass
class Plan:
    """Sorted tile intersections as kernel arrays, shared by the forward and backward pixel kernels."""

    width: int
    height: int
    tile_size: int
    tile_width: int
    tile_height: int
    offsets: np.ndarray  # [C*TH*TW + 1] int64
    flat_ids: np.ndarray  # [M] int32
    radii: np.ndarray  # [C*N, 2] int32, box half extents
    threads: int = 1
    pack: Optional[np.ndarray] = field(default=None, repr=False)  # rows prepared by Project, if any


@RASTERIZERS.register("cpu")
class CpuRasterizer(Rasterizer):
    """numba rasterizer for CPUs: tile-parallel, vectorised over tile rows, float32 or float64."""

    @dataclass(frozen=True)
    class Config:
        #: Worker threads; 0 uses every core the process may run on.
        threads: int = 0

    def render(self, inputs: RasterInputs, settings: RasterSettings) -> RenderOutput:
        kernel_cache.announce()
        means, quats, scales, opacities, colors = inputs.means, inputs.quats, inputs.scales, inputs.opacities, inputs.colors
        viewmats, Ks, width, height, covars = inputs.viewmats, inputs.Ks, inputs.width, inputs.height, inputs.covars
        sh_degree, backgrounds = inputs.sh_degree, inputs.backgrounds
        near_plane, far_plane, eps2d = settings.near_plane, settings.far_plane, settings.eps2d
        render_mode, rasterize_mode, tile_size = settings.render_mode, settings.rasterize_mode, settings.tile_size
        if not 1 <= tile_size <= K.MAX_TILE:
            raise AvatarkitError(f"rasterizer 'cpu' takes tile_size 1..{K.MAX_TILE}, got {tile_size}")
        C, N = viewmats.shape[0], means.shape[0]
        depth_only = render_mode in ("D", "ED")
        colors = None if depth_only else color_layout(colors, sh_degree, C, N)
        use_sh = sh_degree is not None and not depth_only
        setup = Setup(
            width, height, near_plane, far_plane, eps2d, rasterize_mode == "antialiased", render_mode != "RGB",
            sh_degree if use_sh else -1, tile_size, self.config.threads or usable_cores(),
            np.float64 if means.dtype == torch.float64 else np.float32,
        )  # fmt: skip
        campos = campos_from_viewmats(viewmats) if use_sh else None
        if covars is not None:
            quats = scales = None
        means2d, depths, conics, opac, feats, radii, comps = Project.apply(
            setup, means, quats, scales, covars, opacities, colors, viewmats, Ks, campos
        )
        plan, bins = bin_projected(setup, C, N)
        bgs = depth_backgrounds(render_mode, backgrounds, feats.shape[-1], C, feats.dtype)
        render, alphas = PixelStage.apply(means2d, conics, feats, opac, bgs, plan)
        if render_mode in ("ED", "RGB+ED"):
            # Expected depth: accumulated depth over accumulated opacity.
            render = torch.cat([render[..., :-1], render[..., -1:] / alphas.clamp_min(1e-10)], dim=-1)
        proj = Projection(means2d, conics, depths, radii, opac, comps if setup.antialiased else None)
        if means.device.type != "cpu":
            bins = TileBins(*(t.to(means.device) for t in astuple_shallow(bins)))
        meta = build_meta(proj, bins, width, height, tile_size)
        return RenderOutput.split(render.to(means.dtype), alphas.to(means.dtype), meta, render_mode)


def astuple_shallow(bins: TileBins) -> tuple[Tensor, ...]:
    return bins.tiles_per_gauss, bins.isect_ids, bins.flatten_ids, bins.isect_offsets


def color_layout(colors: Tensor, sh_degree: Optional[int], C: int, N: int) -> Tensor:
    """``colors`` with a leading camera axis (1 when shared), checked against ``sh_degree``.

    Returns:
        Features [1 or C, N, D], or SH coefficients [1 or C, N, K, 3].
    """
    if sh_degree is None:
        if colors.dim() == 2 and colors.shape[0] == N:
            return colors[None]
        if colors.dim() == 3 and colors.shape[:2] == (C, N):
            return colors
        raise AvatarkitError(f"colors must be [{N}, D] or [{C}, {N}, D] without sh_degree, got {list(colors.shape)}")
    if not 0 <= sh_degree <= 3:
        raise AvatarkitError(f"sh_degree must be 0..3, got {sh_degree}")
    if colors.dim() == 3 and colors.shape[0] == N and colors.shape[-1] == 3:
        colors = colors[None]
    elif not (colors.dim() == 4 and colors.shape[:2] == (C, N) and colors.shape[-1] == 3):
        raise AvatarkitError(f"SH colors must be [{N}, K, 3] or [{C}, {N}, K, 3], got {list(colors.shape)}")
    k = (sh_degree + 1) ** 2
    if colors.shape[-2] < k:
        raise AvatarkitError(f"sh_degree {sh_degree} needs {k} coefficients per channel, got {colors.shape[-2]}")
    return colors


def depth_backgrounds(render_mode: str, backgrounds: Optional[Tensor], D: int, C: int, dtype) -> Tensor:
    """Backgrounds for the blended features: black by default, depth channel 0, as gsplat."""
    if backgrounds is None:
        return torch.zeros(C, D, dtype=dtype)  # cpu: a numba kernel input (as_array), not moved to the device
    if render_mode == "RGB":
        return backgrounds
    zeros = backgrounds.new_zeros(C, 1)
    return zeros if render_mode in ("D", "ED") else torch.cat([backgrounds, zeros], -1)


def as_array(t: Optional[Tensor], dtype, empty_shape: tuple = ()) -> np.ndarray:
    """A contiguous CPU numpy view (a copy only where needed) of ``t``; zeros of ``empty_shape`` for None."""
    if t is None:
        return np.zeros(empty_shape, dtype)
    return np.ascontiguousarray(t.detach().to("cpu").numpy(), dtype)


def worker_count(setup_threads: int, work: int) -> int:
    return 1 if work < MIN_PARALLEL_WORK else setup_threads


class Project(torch.autograd.Function):
    """Projection of every (camera, Gaussian) pair with ``cpu_projection``, forward and backward."""

    @staticmethod
    def forward(ctx, setup: Setup, means, quats, scales, covars, opacities, colors, viewmats, Ks, campos):
        dt = setup.dtype
        C, N = viewmats.shape[0], means.shape[0]
        use_covars = covars is not None
        arrays = dict(
            means=as_array(means, dt), quats=as_array(quats, dt, (1, 4)), scales=as_array(scales, dt, (1, 3)),
            covars=as_array(covars, dt, (1, 3, 3)), opacities=as_array(opacities, dt),
            colors=as_array(colors if setup.sh_degree < 0 else None, dt, (1, 1, 0)),
            sh=as_array(colors if setup.sh_degree >= 0 else None, dt, (1, 1, 1, 3)),
            campos=as_array(campos, np.float64, (C, 3)), viewmats=as_array(viewmats, np.float64),
            Ks=as_array(Ks, np.float64),
        )  # fmt: skip
        n_color = 0 if colors is None else (3 if setup.sh_degree >= 0 else colors.shape[-1])
        D = n_color + int(setup.depth_channel)
        out = dict(
            means2d=np.empty((C, N, 2), dt), depths=np.empty((C, N), dt), conics=np.empty((C, N, 3), dt),
            opac=np.empty((C, N), dt), comps=np.empty((C, N), dt), radii=np.empty((C, N, 2), np.int32),
            feats=np.empty((C, N, D), dt),
        )  # fmt: skip
        setup.rects = np.empty((C * N, 4), np.int32)
        setup.keys = np.empty(C * N, np.int64)
        setup.pack = pack_table(C * N, D, dt)
        setup.radii = out["radii"]
        tw, th = tile_grid(setup.width, setup.height, setup.tile_size)
        a = arrays
        run_workers(
            P.project_forward,
            (a["means"], a["quats"], a["scales"], a["covars"], use_covars, a["opacities"], a["colors"], a["sh"],
             setup.sh_degree, a["campos"], a["viewmats"], a["Ks"], setup.width, setup.height, setup.near, setup.far,
             setup.eps2d, setup.antialiased, setup.depth_channel, setup.tile_size, tw, th, out["means2d"],
             out["depths"], out["conics"], out["opac"], out["comps"], out["radii"], out["feats"], setup.rects,
             setup.keys, setup.pack),
            worker_count(setup.threads, C * N),
        )  # fmt: skip
        ctx.setup, ctx.arrays, ctx.use_covars = setup, arrays, use_covars
        ctx.inputs = [None if t is None else (t.shape, t.device, t.dtype) for t in
                      (means, quats, scales, covars, opacities, colors, viewmats, Ks, campos)]  # fmt: skip
        device = means.device
        names = ("means2d", "depths", "conics", "opac", "feats", "radii", "comps")
        results = [torch.from_numpy(out[k]).to(device) for k in names]
        ctx.mark_non_differentiable(results[5], results[6])
        return tuple(results)

    @staticmethod
    @timed("raster_backward")
    def backward(ctx, g_means2d, g_depths, g_conics, g_opac, g_feats, _g_radii, _g_comps):
        setup, a = ctx.setup, ctx.arrays
        dt = setup.dtype
        C, N = a["viewmats"].shape[0], a["means"].shape[0]
        n_chunks = -(-N // P.CHUNK)
        grads = dict(
            means=np.empty((N, 3), dt), quats=np.empty_like(a["quats"]), scales=np.empty_like(a["scales"]),
            covars=np.empty_like(a["covars"]), opacities=np.empty(N, dt), colors=np.zeros_like(a["colors"]),
            sh=np.zeros_like(a["sh"]), view=np.empty((n_chunks, C, 4, 4)), campos=np.empty((n_chunks, C, 3)),
        )  # fmt: skip
        g = grads
        run_workers(
            P.project_backward,
            (a["means"], a["quats"], a["scales"], a["covars"], ctx.use_covars, a["opacities"], a["colors"], a["sh"],
             setup.sh_degree, a["campos"], a["viewmats"], a["Ks"], setup.width, setup.height, setup.eps2d,
             setup.antialiased, setup.depth_channel, setup.radii, as_array(g_means2d, dt), as_array(g_depths, dt),
             as_array(g_conics, dt), as_array(g_opac, dt), as_array(g_feats, dt), g["means"], g["quats"],
             g["scales"], g["covars"], g["opacities"], g["colors"], g["sh"], g["view"], g["campos"]),
            worker_count(setup.threads, C * N),
        )  # fmt: skip
        colors = g["sh"] if setup.sh_degree >= 0 else g["colors"]
        order = (g["means"], g["quats"], g["scales"], g["covars"], g["opacities"], colors,
                 g["view"].sum(0), None, g["campos"].sum(0))  # fmt: skip
        out = [None]
        for grad, spec, needed in zip(order, ctx.inputs, ctx.needs_input_grad[1:]):
            if spec is None or grad is None or not needed:
                out.append(None)
                continue
            shape, device, dtype = spec
            out.append(torch.from_numpy(np.ascontiguousarray(grad)).reshape(shape).to(device=device, dtype=dtype))
        return tuple(out)


def bin_projected(setup: Setup, C: int, N: int) -> tuple[Plan, TileBins]:
    """Sorted tile intersections of the Gaussians ``Project`` placed, as kernel arrays and meta tensors."""
    tw, th = tile_grid(setup.width, setup.height, setup.tile_size)
    keys = np.sort(setup.keys)  # depth order; culled Gaussians last
    n_listed = int(np.searchsorted(keys, np.int64(0x7FFFFFFF) << 32))
    offsets, flat_ids, isect_ids = K.bin_intersections(setup.rects, keys, n_listed, max(N, 1), tw, th, C)
    rects = setup.rects
    counts = (rects[:, 2] - rects[:, 0]) * (rects[:, 3] - rects[:, 1])  # [C*N]
    bins = TileBins(
        tiles_per_gauss=torch.from_numpy(counts).reshape(C, N),  # cpu: numba kernel output; forward() moves it to the Gaussians' device
        isect_ids=torch.from_numpy(isect_ids),  # cpu: numba kernel output; forward() moves it to the Gaussians' device
        flatten_ids=torch.from_numpy(flat_ids),  # cpu: numba kernel output; forward() moves it to the Gaussians' device
        isect_offsets=torch.from_numpy(offsets[:-1].astype(np.int32)).reshape(C, th, tw),  # cpu: numba kernel output; forward() moves it to the Gaussians' device
    )
    radii = setup.radii.reshape(C * N, 2)
    plan = Plan(setup.width, setup.height, setup.tile_size, tw, th, offsets, flat_ids, radii, setup.threads, setup.pack)
    return plan, bins


def bin_tiles(proj: Projection, width: int, height: int, tile_size: int, threads: int = 1) -> tuple[Plan, TileBins]:
    """Plan and meta bins for any screen-space Gaussians (tests and benchmarks feed the torch projection)."""
    C, N = proj.depths.shape
    tw, th = tile_grid(width, height, tile_size)
    rects = tile_ranges(proj.means2d.detach(), proj.radii, tile_size, tw, th).reshape(C * N, 4).to(torch.int32)
    bits = proj.depths.detach().float().reshape(-1).view(torch.int32).long()  # [C*N]
    listed = (rects[:, 2] > rects[:, 0]) & (rects[:, 3] > rects[:, 1])
    keys = torch.where(listed, bits, 0x7FFFFFFF) << 32 | torch.arange(C * N, device=bits.device)
    setup = Setup(width, height, 0.0, 0.0, 0.0, False, False, -1, tile_size, threads,
                  np.float64 if proj.means2d.dtype == torch.float64 else np.float32,
                  rects=rects.numpy(), keys=keys.numpy(), radii=proj.radii.cpu().numpy())  # fmt: skip
    return bin_projected(setup, C, N)


def pack_table(rows: int, n_channels: int, dtype) -> np.ndarray:
    """An uninitialised table for ``rows`` packed Gaussians, each row whole 64-byte cache lines.

    Rows are padded to a multiple of 16 columns and the table starts on a line boundary,
    so reading one Gaussian touches one line in float32 (numpy only aligns to 16 bytes).

    Returns:
        The table. [rows, K]
    """
    cols = -(-(K.G_COLOR + n_channels) // 16) * 16
    itemsize = np.dtype(dtype).itemsize
    raw = np.empty(rows * cols * itemsize + 64, np.uint8)
    start = -raw.ctypes.data % 64
    return raw[start : start + rows * cols * itemsize].view(dtype).reshape(rows, cols)


def pack_gaussians(means2d: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor, plan: Plan, dtype) -> np.ndarray:
    """One row per Gaussian with everything the pixel kernels read (columns ``K.G_*``).

    Returns:
        Packed rows, padded to a multiple of 16 columns (a 64-byte line in float32). [C*N, K]
    """
    C, N, D = colors.shape
    pack = pack_table(C * N, D, dtype)
    pack[:, K.G_MX : K.G_MY + 1] = as_array(means2d.reshape(C * N, 2), dtype)
    pack[:, K.G_A : K.G_C + 1] = as_array(conics.reshape(C * N, 3), dtype)
    pack[:, K.G_O] = as_array(opacities.reshape(C * N), dtype)
    pack[:, K.G_RX], pack[:, K.G_RY] = plan.radii[:, 0], plan.radii[:, 1]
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
    deepest = np.empty(plan.offsets.size - 1, np.int64)
    work = K.heaviest_first(np.diff(plan.offsets))
    run_workers(
        K.forward_worker,
        (work, pack, plan.offsets, plan.flat_ids, bg, plan.width, plan.height, plan.tile_size, plan.tile_width,
         plan.tile_height, out_color, out_T, out_last, deepest),
        worker_count(plan.threads, plan.flat_ids.size + work.size * 16),
    )  # fmt: skip
    return out_color, out_T, out_last, deepest


class PixelStage(torch.autograd.Function):
    """Compositing of projected Gaussians with the numba kernels, forward and backward."""

    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, backgrounds, plan: Plan):
        dtype = np.float64 if means2d.dtype == torch.float64 else np.float32
        pack = plan.pack if plan.pack is not None else pack_gaussians(means2d, conics, colors, opacities, plan, dtype)
        bg = as_array(backgrounds, pack.dtype)
        out_color, out_T, out_last, deepest = forward_kernels(pack, bg, plan)
        ctx.plan, ctx.pack, ctx.bg, ctx.last, ctx.deepest, ctx.T = plan, pack, bg, out_last, deepest, out_T
        ctx.shapes = [(t.shape, t.device, t.dtype) for t in (means2d, conics, colors, opacities, backgrounds)]
        device = means2d.device
        T = torch.from_numpy(out_T)  # cpu: numba kernel output, moved with the result below
        return torch.from_numpy(out_color).to(device), (1 - T[..., None]).to(device)

    @staticmethod
    @timed("raster_backward")
    def backward(ctx, g_render, g_alphas):
        plan, pack, T = ctx.plan, ctx.pack, ctx.T
        G, D = pack.shape[0], ctx.bg.shape[1]
        g_color = as_array(g_render, pack.dtype)
        buf = np.empty((plan.flat_ids.size, 6 + D), pack.dtype)
        work = K.heaviest_first(ctx.deepest)
        run_workers(
            K.backward_worker,
            (work, pack, plan.offsets, plan.flat_ids, ctx.bg, plan.width, plan.height, plan.tile_size,
             plan.tile_width, plan.tile_height, g_color, as_array(g_alphas[..., 0], pack.dtype), T, ctx.last, buf),
            worker_count(plan.threads, plan.flat_ids.size + work.size * 16),
        )  # fmt: skip
        grads = (np.empty((G, 2), pack.dtype), np.empty((G, 3), pack.dtype), np.empty((G, D), pack.dtype),
                 np.empty(G, pack.dtype))  # fmt: skip
        K.gather_grads(buf, plan.flat_ids, grads[0], grads[1], grads[3], grads[2])
        g_bg = np.einsum("chwd,chw->cd", g_color, T) if ctx.needs_input_grad[4] else np.zeros_like(ctx.bg)  # [C, D]
        out = [torch.from_numpy(g).reshape(shape).to(device=device, dtype=dtype)
               for g, (shape, device, dtype) in zip((*grads, g_bg), ctx.shapes)]  # fmt: skip
        return (*out, None)


def _warm_up() -> None:
    """Renders tiny scenes forward and backward through every path the commands use."""
    from avatarkit.rasterizers.base import rasterize

    gen = torch.Generator().manual_seed(0)
    n = 64
    means = torch.randn(n, 3, generator=gen) * 0.3 + torch.tensor([0.0, 0.0, 3.0])  # cpu: warms up the numba kernels, CPU only
    quats = torch.randn(n, 4, generator=gen)  # cpu: warms up the numba kernels, CPU only
    scales = torch.rand(n, 3, generator=gen) * 0.1 + 0.02  # cpu: warms up the numba kernels, CPU only
    opacities = torch.rand(n, generator=gen)  # cpu: warms up the numba kernels, CPU only
    viewmats, Ks = torch.eye(4)[None], torch.tensor([[[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]]])  # cpu: warms up the numba kernels, CPU only
    covars = torch.diag_embed(scales**2)
    sh = torch.randn(n, 16, 3, generator=gen)  # cpu: warms up the numba kernels, CPU only
    cases = [
        dict(quats=quats, scales=scales, colors=sh, sh_degree=3, render_mode="RGB"),  # the 3DGS layout
        dict(quats=None, scales=None, covars=covars, colors=torch.rand(n, 3, generator=gen)),  # Σ = TΣTᵀ; cpu: warms up the numba kernels, CPU only
        dict(quats=quats, scales=scales, colors=sh[:, :1].clone(), sh_degree=0, render_mode="RGB+ED"),  # render command
    ]
    # float32 only: what the commands run; the float64 variants serve gradient checks.
    for mode in ("classic", "antialiased"):
        for case in cases:
            inputs = {k: v.requires_grad_() if torch.is_tensor(v) else v for k, v in case.items()}
            render, alpha, _ = rasterize(means.requires_grad_(), opacities=opacities, viewmats=viewmats, Ks=Ks,
                                         width=32, height=32, backgrounds=torch.ones(1, 3), rasterize_mode=mode,  # cpu: warms up the numba kernels, CPU only
                                         backend="cpu", **inputs)  # fmt: skip
            (render.sum() + alpha.sum()).backward()


kernel_cache.register("rasterizer", (K, P), _warm_up)
