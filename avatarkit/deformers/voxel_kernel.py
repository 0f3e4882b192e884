"""numba kernels of GART's voxel lookup and its gradients (:class:`~avatarkit.deformers.skinning_weights.VoxelWeights`).

The lookup is ``grid_sample`` (trilinear, ``align_corners=True``, border padding) of the
volume cat(base + correction, extra) [C, D, H, W] at normalised positions u ∈ [−1, 1]³
(x along W, y along H, z along D). PyTorch's 3-D sampler reads a point's C channels a
whole D·H·W plane apart, one cache line per channel and corner; these kernels first pack
the volume channel-last, [D·H·W, C], so that each corner is one contiguous row, and the
sum base + correction is formed there, in the same pass.

With a node index i = (u + 1)/2 · (n − 1) clipped to [0, n − 1] along each axis, a
value is Σ over the cell's 8 corners of the product of (1 − t) or t per axis. Its
gradient:

- w.r.t. u, the product's derivative along each axis times (n − 1)/2, zero where the
  coordinate was clipped (at the border too, as ``grid_sample``'s);
- w.r.t. the volume, each point's upstream row scattered to its 8 corners with the same
  weights; the base takes none, the correction and the extra channels take theirs.

Every output value is computed by one work item, and the scatter runs in point order on
one worker, so the results do not depend on the number of threads.
"""

from __future__ import annotations

import sys

import numba
import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from avatarkit.numba_runtime import cache as kernel_cache
from avatarkit.numba_runtime.jit import JIT, next_item  # the project's numba cache and settings
from avatarkit.numba_runtime.pool import run_workers, usable_cores

#: Points per work item of the lookup and of the position gradient.
CHUNK = 1024
#: Grid nodes per work item of packing and unpacking.
BLOCK = 512
#: Below this many output values one thread does the work. The order of the SSIM kernel's
#: measured threshold, where waking a second thread cost more than it saved; not tuned here.
MIN_PARALLEL_VALUES = 1 << 16


@numba.njit(inline="always", **JIT)
def axis(u, n):
    """Along one axis of n nodes: the cell's lower node, the fraction past it, d(index)/du."""
    half = 0.5 * (n - 1)
    i = (u + 1.0) * half
    slope = half
    if not i > 0.0:  # NaN too
        i, slope = 0.0, 0.0
    elif i >= n - 1:
        i, slope = n - 1.0, 0.0
    lo = min(int(i), max(n - 2, 0))
    return lo, i - lo, slope


@numba.njit(inline="always", **JIT)
def cell(u, n, D, H, W):
    """Point n's cell: its first node's row, the steps to the next node along x, y, z, the
    fractions and the slopes."""
    x0, tx, gx = axis(u[n, 0], W)
    y0, ty, gy = axis(u[n, 1], H)
    z0, tz, gz = axis(u[n, 2], D)
    sx, sy, sz = (1 if W > 1 else 0), (W if H > 1 else 0), (H * W if D > 1 else 0)
    return (z0 * H + y0) * W + x0, sx, sy, sz, tx, ty, tz, gx, gy, gz


@numba.njit(inline="always", **JIT)
def corners(s, sx, sy, sz, tx, ty, tz):
    """The cell's 8 corner rows and their trilinear weights, in the order (z, y, x) = 000,
    001, 010, 011, 100, …: bit 0 steps along x, bit 1 along y, bit 2 along z."""
    ax, ay, az = 1.0 - tx, 1.0 - ty, 1.0 - tz
    rows = (s, s + sx, s + sy, s + sy + sx, s + sz, s + sz + sx, s + sz + sy, s + sz + sy + sx)
    weights = (az * ay * ax, az * ay * tx, az * ty * ax, az * ty * tx, tz * ay * ax, tz * ay * tx, tz * ty * ax,
               tz * ty * tx)  # fmt: skip
    return rows, weights


@numba.njit(**JIT)
def pack_worker(counter, base, correction, extra, packed):
    """packed[s, c] = base[c, s] + correction[c, s] for c < J, extra[c − J, s] after.
    base, correction [J, S], extra [K, S], packed [S, J + K]"""
    J, S = base.shape
    K = extra.shape[0]
    n_items = (S + BLOCK - 1) // BLOCK
    while True:
        item = next_item(counter, n_items)
        if item < 0:
            break
        lo, hi = item * BLOCK, min(S, (item + 1) * BLOCK)
        for c in range(J):
            for s in range(lo, hi):
                packed[s, c] = base[c, s] + correction[c, s]
        for k in range(K):
            for s in range(lo, hi):
                packed[s, J + k] = extra[k, s]


@numba.njit(**JIT)
def unpack_worker(counter, grad, J, grad_correction, grad_extra):
    """The transpose of packing for the gradient: grad [S, J + K] → [J, S] and [K, S]."""
    S = grad.shape[0]
    K = grad.shape[1] - J
    n_items = (S + BLOCK - 1) // BLOCK
    while True:
        item = next_item(counter, n_items)
        if item < 0:
            break
        lo, hi = item * BLOCK, min(S, (item + 1) * BLOCK)
        if grad_correction.shape[0]:
            for c in range(J):
                for s in range(lo, hi):
                    grad_correction[c, s] = grad[s, c]
        if grad_extra.shape[0]:
            for k in range(K):
                for s in range(lo, hi):
                    grad_extra[k, s] = grad[s, J + k]


@numba.njit(**JIT)
def lookup_worker(counter, u, packed, shape, out):
    """out[n] = trilinear lookup of packed at u[n]. u [N, 3], packed [S, C], out [N, C]"""
    D, H, W = shape[0], shape[1], shape[2]
    N, C = out.shape
    n_items = (N + CHUNK - 1) // CHUNK
    while True:
        item = next_item(counter, n_items)
        if item < 0:
            break
        for n in range(item * CHUNK, min(N, (item + 1) * CHUNK)):
            s, sx, sy, sz, tx, ty, tz, _, _, _ = cell(u, n, D, H, W)
            rows, w = corners(s, sx, sy, sz, tx, ty, tz)
            for c in range(C):
                value = 0.0
                for k in range(8):
                    value += w[k] * packed[rows[k], c]
                out[n, c] = value


@numba.njit(**JIT)
def backward_worker(counter, u, packed, shape, grad_out, want_u, grad_u, grad_packed):
    """Item 0 scatters grad_out into grad_packed [S, C] in point order; the others fill
    grad_u [N, 3] a chunk of points each (when ``want_u``)."""
    D, H, W = shape[0], shape[1], shape[2]
    N, C = grad_out.shape
    n_chunks = (N + CHUNK - 1) // CHUNK if want_u else 0
    scatter = grad_packed.shape[0] > 0
    while True:
        item = next_item(counter, n_chunks + 1)
        if item < 0:
            break
        if item == 0:
            if not scatter:
                continue
            for n in range(N):
                s, sx, sy, sz, tx, ty, tz, _, _, _ = cell(u, n, D, H, W)
                rows, w = corners(s, sx, sy, sz, tx, ty, tz)
                # One corner at a time: along an axis of one node two corners are the same row.
                for k in range(8):
                    for c in range(C):
                        grad_packed[rows[k], c] += w[k] * grad_out[n, c]
            continue
        for n in range((item - 1) * CHUNK, min(N, item * CHUNK)):
            s, sx, sy, sz, tx, ty, tz, gx, gy, gz = cell(u, n, D, H, W)
            rows, _ = corners(s, sx, sy, sz, tx, ty, tz)
            ax, ay, az = 1.0 - tx, 1.0 - ty, 1.0 - tz
            r000, r001, r010, r011 = packed[rows[0]], packed[rows[1]], packed[rows[2]], packed[rows[3]]
            r100, r101, r110, r111 = packed[rows[4]], packed[rows[5]], packed[rows[6]], packed[rows[7]]
            g = grad_out[n]
            dx = dy = dz = 0.0
            for c in range(C):
                # Differences along x on the four x-edges, then their blends.
                e00, e01, e10, e11 = r001[c] - r000[c], r011[c] - r010[c], r101[c] - r100[c], r111[c] - r110[c]
                l00 = ax * r000[c] + tx * r001[c]
                l01 = ax * r010[c] + tx * r011[c]
                l10 = ax * r100[c] + tx * r101[c]
                l11 = ax * r110[c] + tx * r111[c]
                dx += g[c] * (az * (ay * e00 + ty * e01) + tz * (ay * e10 + ty * e11))
                dy += g[c] * (az * (l01 - l00) + tz * (l11 - l10))
                dz += g[c] * ((ay * l10 + ty * l11) - (ay * l00 + ty * l01))
            grad_u[n, 0] = dx * gx
            grad_u[n, 1] = dy * gy
            grad_u[n, 2] = dz * gz


def _threads(values: int) -> int:
    return usable_cores() if values >= MIN_PARALLEL_VALUES else 1


class VoxelLookup(torch.autograd.Function):
    """Trilinear lookup of cat(base + correction, extra) at normalised CPU positions,
    differentiable w.r.t. the positions, the correction and the extra channels."""

    @staticmethod
    def forward(ctx, u: Tensor, base: Tensor, correction: Tensor, extra: Tensor) -> Tensor:  # noqa: D102
        """u [N, 3]; base, correction [J, D, H, W]; extra [K, D, H, W] (K may be 0) → [N, J + K]"""
        kernel_cache.announce()
        J, D, H, W = base.shape
        K, dtype = extra.shape[0], base.dtype
        S, C, N = D * H * W, J + extra.shape[0], u.shape[0]
        flat = [t.detach().to(dtype).reshape(len(t), S).contiguous().numpy() for t in (base, correction, extra)]
        packed = np.empty((S, C), flat[0].dtype)
        run_workers(pack_worker, (*flat, packed), _threads(S * C))
        u_np = u.detach().to(dtype).contiguous().numpy()
        shape = np.array([D, H, W], np.int64)
        out = np.empty((N, C), packed.dtype)
        run_workers(lookup_worker, (u_np, packed, shape, out), _threads(N * C))
        ctx.save_for_backward(torch.from_numpy(u_np), torch.from_numpy(packed))  # cpu: numba kernel, CPU tensors only
        ctx.dims, ctx.dtype, ctx.u_dtype = (J, K, D, H, W), dtype, u.dtype
        return torch.from_numpy(out)  # cpu: numba kernel, CPU tensors only

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, None, Tensor | None, Tensor | None]:  # noqa: D102
        u, packed = (t.numpy() for t in ctx.saved_tensors)
        J, K, D, H, W = ctx.dims
        want_u, _, want_corr, want_extra = ctx.needs_input_grad
        want_grid = want_corr or (want_extra and K > 0)
        g = grad.detach().to(ctx.dtype).contiguous().numpy()
        grad_u = np.empty((u.shape[0] if want_u else 0, 3), packed.dtype)
        grad_packed = np.zeros(packed.shape if want_grid else (0, packed.shape[1]), packed.dtype)
        shape = np.array([D, H, W], np.int64)
        run_workers(backward_worker, (u, packed, shape, g, want_u, grad_u, grad_packed), _threads(g.size))
        grad_corr = grad_extra = None
        if want_grid:
            gc = np.empty((J if want_corr else 0, D * H * W), packed.dtype)
            ge = np.empty((K if want_extra else 0, D * H * W), packed.dtype)
            run_workers(unpack_worker, (grad_packed, J, gc, ge), _threads(grad_packed.size))
            grad_corr = torch.from_numpy(gc).view(J, D, H, W) if want_corr else None  # cpu: numba kernel, CPU tensors only
            grad_extra = torch.from_numpy(ge).view(K, D, H, W) if want_extra else None  # cpu: numba kernel, CPU tensors only
        return (torch.from_numpy(grad_u).to(ctx.u_dtype) if want_u else None), None, grad_corr, grad_extra


def _warm_up() -> None:
    """Compiles the float32 variants that training calls (float64 serves gradient checks)."""
    base = torch.rand(3, 2, 3, 4)  # cpu: warms up the numba kernel, CPU only
    u = (torch.rand(5, 3) * 2.4 - 1.2).requires_grad_(True)  # cpu: warms up the numba kernel, CPU only
    corr, extra = torch.zeros(3, 2, 3, 4, requires_grad=True), torch.zeros(1, 2, 3, 4, requires_grad=True)  # cpu: warms up the numba kernel, CPU only
    VoxelLookup.apply(u, base, corr, extra).sum().backward()


kernel_cache.register("voxel lookup", (sys.modules[__name__],), _warm_up)
