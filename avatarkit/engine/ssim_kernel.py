"""numba kernels of the training loss's mean L1 and mean SSIM, and their gradient w.r.t. the prediction.

The SSIM is the 3DGS training variant (:func:`avatarkit.engine.losses.ssim_torch`): per
channel, a separable Gaussian window G with zero padding filters five moment images,
μx = G x, μy = G y, Exx = G x², Eyy = G y², Exy = G xy, and with σxx = Exx − μx²,
σyy = Eyy − μy², σxy = Exy − μx μy,

    S = A1 A2 / (B1 B2),  A1 = 2 μx μy + C1,  A2 = 2 σxy + C2,  B1 = μx² + μy² + C1,  B2 = σxx + σyy + C2.

The term is L = mean S over N = C·H·W values. Through the moments, at each pixel

    ∂S/∂μx  = 2 μy (A2 − A1) / (B1 B2) − 2 μx S (1/B1 − 1/B2),
    ∂S/∂Exx = −S / B2,
    ∂S/∂Exy = 2 A1 / (B1 B2),

and since μx = G x, Exx = G x², Exy = G (x y), the chain rule through a linear filter is
its transpose: ∂L/∂x = (Gᵀ ∂S/∂μx + 2 x · Gᵀ ∂S/∂Exx + y · Gᵀ ∂S/∂Exy) / N. An odd,
symmetric window with zero padding is its own transpose (tap k − i equals tap i − k),
so the gradient filters three maps with the same window. The forward pass keeps the
three maps; the backward pass filters them and adds the L1 term's w₁ sign(x − y), for
whatever weights the loss gives the two terms. Both passes run over
(channel, band of rows) items: each horizontally filters its band and the window's
halo of rows, then filters vertically. Every value is computed by one item, whichever
worker runs it, and the means sum per-row sums in row order, so the results do not
depend on the number of threads.

The moments are float32 for float32 images, like the PyTorch path: σ = E[x²] − μ²
cancels there, so both paths round alike; the row sums are float64.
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

#: Rows per work item: enough that the halo's extra horizontal filtering stays small,
#: few enough that a 128² image gives both cores several items per channel.
BAND = 32
#: Below this many values (pixels × channels) one thread does the work: waking another costs more
#: than it saves (128² RGB, forward and backward: 1.2 ms on one thread, 1.6 ms on two, at load 5).
MIN_PARALLEL_VALUES = 1 << 17


@numba.njit(inline="always", **JIT)
def filter_rows(padded, taps, out):
    """Filters each padded signal along its length (one image row, zero-padded by the window's radius).

    Args:
        padded: signals, zero beyond the row. [S, W + 2r]
        taps: the window. [2r + 1]
        out: filtered signals. [S, W]
    """
    W = out.shape[1]
    for s in range(out.shape[0]):
        o, p = out[s], padded[s]
        o[:] = 0
        for k in range(taps.size):
            t = taps[k]
            for j in range(W):
                o[j] += t * p[j + k]


@numba.njit(inline="always", **JIT)
def filter_column(rows, first, row, height, taps, out):
    """Filters horizontally filtered rows along the image's columns at one output row.

    Args:
        rows: horizontally filtered signals of image rows ``first`` onwards. [S, R, W]
        first: the image row of ``rows[:, 0]``.
        row: the output row.
        height: the image's height; rows outside it are zero.
        taps: the window. [2r + 1]
        out: filtered signals at ``row``. [S, W]
    """
    r = taps.size // 2
    out[:] = 0
    for k in range(taps.size):
        src = row + k - r
        if 0 <= src < height:
            t = taps[k]
            for s in range(out.shape[0]):
                o, h = out[s], rows[s, src - first]
                for j in range(out.shape[1]):
                    o[j] += t * h[j]


@numba.njit(inline="always", **JIT)
def ssim_terms(m, j, c1, c2):
    """A1, A2, B1, B2 of the SSIM at column ``j`` from the filtered moments ``m`` [5, W] (μx, μy, Exx, Eyy, Exy)."""
    mx, my = m[0, j], m[1, j]
    a1 = mx * my + mx * my + c1
    a2 = (m[4, j] - mx * my) + (m[4, j] - mx * my) + c2
    b1 = mx * mx + my * my + c1
    b2 = m[2, j] - mx * mx + m[3, j] - my * my + c2
    return a1, a2, b1, b2


@numba.njit(**JIT)
def forward_worker(counter, x, y, taps, consts, want_grad, ssim_sums, abs_sums, partials):
    """One worker of the forward pass: per-row sums of S and |x − y|, and with ``want_grad`` the
    maps ∂S/∂(μx, Exx, Exy).

    Args:
        counter: shared work counter (``next_item``). [1] int64
        x: prediction. [H, W, C]
        y: target. [H, W, C]
        taps: the window. [2r + 1]
        consts: C1, C2, 1, in the images' dtype (a float64 literal would promote float32 arithmetic). [3]
        want_grad: whether to write ``partials``.
        ssim_sums: per channel and row, the sum of S. [C, H] float64
        abs_sums: per channel and row, the sum of |x − y|. [C, H] float64
        partials: ∂S/∂μx, ∂S/∂Exx, ∂S/∂Exy per pixel. [3, C, H, W]
    """
    H, W, C = x.shape
    r = taps.size // 2
    c1, c2, one = consts[0], consts[1], consts[2]
    padded = np.zeros((5, W + 2 * r), x.dtype)  # the pads stay zero
    rows = np.empty((5, BAND + 2 * r, W), x.dtype)
    m = np.empty((5, W), x.dtype)
    s_row = np.empty(W, x.dtype)
    n_bands = (H + BAND - 1) // BAND
    while True:
        i = next_item(counter, C * n_bands)
        if i < 0:
            break
        c, r0 = i // n_bands, (i % n_bands) * BAND
        r1, first = min(H, r0 + BAND), max(0, r0 - r)
        for row in range(first, min(H, r1 + r)):
            for j in range(W):
                xv, yv = x[row, j, c], y[row, j, c]
                padded[0, r + j], padded[1, r + j] = xv, yv
                padded[2, r + j], padded[3, r + j], padded[4, r + j] = xv * xv, yv * yv, xv * yv
            filter_rows(padded, taps, rows[:, row - first])
        for row in range(r0, r1):
            filter_column(rows, first, row, H, taps, m)
            total, l1 = 0.0, 0.0
            for j in range(W):
                a1, a2, b1, b2 = ssim_terms(m, j, c1, c2)
                s_row[j] = a1 * a2 / (b1 * b2)
                total += s_row[j]
                l1 += abs(x[row, j, c] - y[row, j, c])
            ssim_sums[c, row], abs_sums[c, row] = total, l1
            if want_grad:
                for j in range(W):
                    a1, a2, b1, b2 = ssim_terms(m, j, c1, c2)
                    mx, my, s = m[0, j], m[1, j], s_row[j]
                    inv = one / (b1 * b2)
                    partials[0, c, row, j] = (my + my) * (a2 - a1) * inv - (mx + mx) * s * (one / b1 - one / b2)
                    partials[1, c, row, j] = -s / b2
                    partials[2, c, row, j] = (a1 + a1) * inv


@numba.njit(**JIT)
def backward_worker(counter, x, y, taps, weights, partials, grad):
    """One worker of the backward pass: with w_s, w_1 = ``weights``,
    ∂L/∂x = w_s (G ∂S/∂μx + 2x · G ∂S/∂Exx + y · G ∂S/∂Exy) + w_1 sign(x − y).

    Args:
        counter: shared work counter (``next_item``). [1] int64
        x: prediction. [H, W, C]
        y: target. [H, W, C]
        taps: the window. [2r + 1]
        weights: ∂L/∂(mean S) / N and ∂L/∂(mean |x − y|) / N, in the images' dtype. [2]
        partials: ∂S/∂μx, ∂S/∂Exx, ∂S/∂Exy per pixel (``forward_worker``). [3, C, H, W]
        grad: ∂L/∂x. [H, W, C]
    """
    H, W, C = x.shape
    r = taps.size // 2
    w_ssim, w_l1 = weights[0], weights[1]
    padded = np.zeros((3, W + 2 * r), x.dtype)
    rows = np.empty((3, BAND + 2 * r, W), x.dtype)
    m = np.empty((3, W), x.dtype)
    n_bands = (H + BAND - 1) // BAND
    while True:
        i = next_item(counter, C * n_bands)
        if i < 0:
            break
        c, r0 = i // n_bands, (i % n_bands) * BAND
        r1, first = min(H, r0 + BAND), max(0, r0 - r)
        for row in range(first, min(H, r1 + r)):
            for s in range(3):
                padded[s, r : r + W] = partials[s, c, row]
            filter_rows(padded, taps, rows[:, row - first])
        for row in range(r0, r1):
            filter_column(rows, first, row, H, taps, m)
            for j in range(W):
                xv, yv = x[row, j, c], y[row, j, c]
                g = w_ssim * (m[0, j] + (xv + xv) * m[1, j] + yv * m[2, j])
                grad[row, j, c] = g + w_l1 * np.sign(xv - yv)  # sign(0) = 0, as autograd's |·|


def l1_and_ssim(
    x: np.ndarray, y: np.ndarray, taps: np.ndarray, want_grad: bool, threads: int
) -> tuple[float, float, np.ndarray | None]:
    """Mean absolute error and mean SSIM of two images, and what their gradient needs.

    Args:
        x: prediction, float32 or float64. [H, W, C]
        y: target, same dtype and shape. [H, W, C]
        taps: the window, odd length, symmetric, same dtype. [2r + 1]
        want_grad: whether to keep ∂S/∂(μx, Exx, Exy) for ``l1_and_ssim_grad``.
        threads: worker threads (the caller's included); the results do not depend on it.

    Returns:
        mean |x − y| and mean S over every pixel and channel, and the partials [3, C, H, W] or None.
    """
    H, W, C = x.shape
    consts = np.array([0.01**2, 0.03**2, 1.0], x.dtype)
    ssim_sums, abs_sums = np.empty((C, H), np.float64), np.empty((C, H), np.float64)
    partials = np.empty((3, C, H, W) if want_grad else (3, 0, 0, 0), x.dtype)
    run_workers(forward_worker, (x, y, taps, consts, want_grad, ssim_sums, abs_sums, partials), threads)
    n = C * H * W
    return float(abs_sums.sum()) / n, float(ssim_sums.sum()) / n, partials if want_grad else None


def l1_and_ssim_grad(x: np.ndarray, y: np.ndarray, taps: np.ndarray, partials: np.ndarray, d_l1: float,
                     d_ssim: float, threads: int) -> np.ndarray:  # fmt: skip
    """Gradient w.r.t. ``x`` of a loss with ∂L/∂(mean |x − y|) = ``d_l1`` and ∂L/∂(mean S) = ``d_ssim``.

    Args:
        x, y, taps, threads: as for ``l1_and_ssim``.
        partials: ``l1_and_ssim``'s third result. [3, C, H, W]

    Returns:
        ∂L/∂x. [H, W, C]
    """
    grad = np.empty_like(x)
    weights = np.array([d_ssim / x.size, d_l1 / x.size], x.dtype)
    run_workers(backward_worker, (x, y, taps, weights, partials, grad), threads)
    return grad


class FusedL1SSIM(torch.autograd.Function):
    """Mean absolute error and mean SSIM of CPU images, differentiable w.r.t. the prediction only.

    One backward kernel gives the gradient of any weighting of the two, so the L1 term
    costs no PyTorch ops over the image either way.
    """

    @staticmethod
    def forward(ctx, a: Tensor, b: Tensor, taps: Tensor, want_grad: bool) -> tuple[Tensor, Tensor]:  # noqa: D102
        kernel_cache.announce()
        a, b = a.detach().contiguous(), b.detach().contiguous()
        ctx.threads = usable_cores() if a.numel() >= MIN_PARALLEL_VALUES else 1
        l1, ssim, partials = l1_and_ssim(a.numpy(), b.numpy(), taps.numpy(), want_grad, ctx.threads)
        if partials is not None:
            ctx.save_for_backward(a, b, taps, torch.from_numpy(partials))  # cpu: numba kernel, CPU tensors only
        return torch.tensor(l1, dtype=a.dtype), torch.tensor(ssim, dtype=a.dtype)  # cpu: numba kernel, CPU tensors only

    @staticmethod
    @once_differentiable
    def backward(ctx, d_l1: Tensor, d_ssim: Tensor) -> tuple[Tensor, None, None, None]:  # noqa: D102
        a, b, taps, partials = (t.numpy() for t in ctx.saved_tensors)
        grad = l1_and_ssim_grad(a, b, taps, partials, float(d_l1), float(d_ssim), ctx.threads)
        return torch.from_numpy(grad), None, None, None  # cpu: numba kernel, CPU tensors only


def _warm_up() -> None:
    """Compiles the float32 variant that training calls (float64 serves gradient checks)."""
    x = np.linspace(0.0, 1.0, 9 * 7 * 3, dtype=np.float32).reshape(9, 7, 3)
    taps = np.full(11, 1 / 11, np.float32)
    _, _, partials = l1_and_ssim(x, x[::-1].copy(), taps, True, 1)
    l1_and_ssim_grad(x, x[::-1].copy(), taps, partials, 1.0, 1.0, 1)


kernel_cache.register("SSIM loss", (sys.modules[__name__],), _warm_up)
