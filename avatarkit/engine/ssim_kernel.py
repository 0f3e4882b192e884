"""numba kernels of the training SSIM: its mean over an image and the gradient w.r.t. the prediction.

The SSIM is the 3DGS training variant (:func:`avatarkit.engine.losses.ssim_torch`): per
channel, a separable Gaussian window G with zero padding filters five moment images,
μx = G x, μy = G y, Exx = G x², Eyy = G y², Exy = G xy, and with σxx = Exx − μx²,
σyy = Eyy − μy², σxy = Exy − μx μy,

    S = A1 A2 / (B1 B2),  A1 = 2 μx μy + C1,  A2 = 2 σxy + C2,  B1 = μx² + μy² + C1,  B2 = σxx + σyy + C2.

The loss is L = mean S over N = C·H·W values. Through the moments, at each pixel

    ∂S/∂μx  = 2 μy (A2 − A1) / (B1 B2) − 2 μx S (1/B1 − 1/B2),
    ∂S/∂Exx = −S / B2,
    ∂S/∂Exy = 2 A1 / (B1 B2),

and since μx = G x, Exx = G x², Exy = G (x y), the chain rule through a linear filter is
its transpose: ∂L/∂x = (Gᵀ ∂S/∂μx + 2 x · Gᵀ ∂S/∂Exx + y · Gᵀ ∂S/∂Exy) / N. An odd,
symmetric window with zero padding is its own transpose (tap k − i equals tap i − k),
so the gradient filters three maps with the same window. Both passes run over
(channel, band of rows) items: each horizontally filters its band and the window's
halo of rows, then filters vertically. Every value is computed by one item, whichever
worker runs it, and the mean sums per-row sums in row order, so the results do not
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

from avatarkit.rasterizers.cpu_kernels import JIT, next_item  # the project's numba cache and settings
from avatarkit.rasterizers import kernel_cache
from avatarkit.rasterizers.cpu_pool import run_workers, usable_cores

#: Rows per work item: enough that the halo's extra horizontal filtering stays small,
#: few enough that a 128² image gives both cores several items per channel.
BAND = 32
#: Below this many values (pixels × channels) one thread does the work: waking another costs more than it saves.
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


@numba.njit(**JIT)
def ssim_worker(counter, x, y, taps, consts, want_grad, row_sums, partials):
    """One worker of the forward pass: SSIM row sums and, with ``want_grad``, the maps ∂S/∂(μx, Exx, Exy).

    Args:
        counter: shared work counter (``next_item``). [1] int64
        x: prediction. [H, W, C]
        y: target. [H, W, C]
        taps: the window. [2r + 1]
        consts: C1, C2, 1, in the images' dtype (a float64 literal would promote float32 arithmetic). [3]
        want_grad: whether to write ``partials``.
        row_sums: per channel and row, the sum of S. [C, H] float64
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
            total = 0.0
            for j in range(W):
                mx, my = m[0, j], m[1, j]
                a1 = mx * my + mx * my + c1
                a2 = (m[4, j] - mx * my) * (one + one) + c2
                b1 = mx * mx + my * my + c1
                b2 = m[2, j] - mx * mx + m[3, j] - my * my + c2
                s_row[j] = a1 * a2 / (b1 * b2)
                total += s_row[j]
            row_sums[c, row] = total
            if want_grad:
                for j in range(W):
                    mx, my, s = m[0, j], m[1, j], s_row[j]
                    a1 = mx * my + mx * my + c1
                    a2 = (m[4, j] - mx * my) * (one + one) + c2
                    b1 = mx * mx + my * my + c1
                    b2 = m[2, j] - mx * mx + m[3, j] - my * my + c2
                    inv = one / (b1 * b2)
                    partials[0, c, row, j] = (my + my) * (a2 - a1) * inv - (mx + mx) * s * (one / b1 - one / b2)
                    partials[1, c, row, j] = -s / b2
                    partials[2, c, row, j] = (a1 + a1) * inv


@numba.njit(**JIT)
def gradient_worker(counter, x, y, taps, scale, partials, grad):
    """One worker of the gradient: ∂L/∂x = scale · (G ∂S/∂μx + 2x · G ∂S/∂Exx + y · G ∂S/∂Exy).

    Args:
        counter: shared work counter (``next_item``). [1] int64
        x: prediction. [H, W, C]
        y: target. [H, W, C]
        taps: the window. [2r + 1]
        scale: 1 / N, in the images' dtype. [1]
        partials: ∂S/∂μx, ∂S/∂Exx, ∂S/∂Exy per pixel (``ssim_worker``). [3, C, H, W]
        grad: ∂(mean S)/∂x. [H, W, C]
    """
    H, W, C = x.shape
    r = taps.size // 2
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
                xv = x[row, j, c]
                grad[row, j, c] = scale[0] * (m[0, j] + (xv + xv) * m[1, j] + y[row, j, c] * m[2, j])


def mean_ssim(
    x: np.ndarray, y: np.ndarray, taps: np.ndarray, want_grad: bool, threads: int
) -> tuple[float, np.ndarray | None]:
    """Mean SSIM of two images and, with ``want_grad``, its gradient w.r.t. ``x``.

    Args:
        x: prediction, float32 or float64. [H, W, C]
        y: target, same dtype and shape. [H, W, C]
        taps: the window, odd length, symmetric, same dtype. [2r + 1]
        want_grad: whether to compute the gradient.
        threads: worker threads (the caller's included); the results do not depend on it.

    Returns:
        The mean over every pixel and channel, and ∂mean/∂x [H, W, C] or None.
    """
    H, W, C = x.shape
    consts = np.array([0.01**2, 0.03**2, 1.0], x.dtype)
    row_sums = np.empty((C, H), np.float64)
    partials = np.empty((3, C, H, W) if want_grad else (3, 0, 0, 0), x.dtype)
    run_workers(ssim_worker, (x, y, taps, consts, want_grad, row_sums, partials), threads)
    mean = float(row_sums.sum()) / (C * H * W)
    if not want_grad:
        return mean, None
    grad = np.empty_like(x)
    run_workers(gradient_worker, (x, y, taps, np.array([1.0 / (C * H * W)], x.dtype), partials, grad), threads)
    return mean, grad


class FusedSSIM(torch.autograd.Function):
    """Mean SSIM of CPU images by ``mean_ssim``, differentiable w.r.t. the prediction only.

    The forward computes the gradient too when it will be needed (one pass over the
    moments instead of keeping them); the backward only scales it.
    """

    @staticmethod
    def forward(ctx, a: Tensor, b: Tensor, taps: Tensor, want_grad: bool) -> Tensor:  # noqa: D102
        kernel_cache.announce()
        x, y = a.detach().contiguous().numpy(), b.detach().contiguous().numpy()
        threads = usable_cores() if x.size >= MIN_PARALLEL_VALUES else 1
        mean, grad = mean_ssim(x, y, taps.numpy(), want_grad, threads)
        if grad is not None:
            ctx.save_for_backward(torch.from_numpy(grad))
        return torch.tensor(mean, dtype=a.dtype)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor) -> tuple[Tensor, None, None, None]:  # noqa: D102
        (grad,) = ctx.saved_tensors
        return grad * grad_out, None, None, None


def _warm_up() -> None:
    """Compiles the float32 variant that training calls (float64 serves gradient checks)."""
    x = np.linspace(0.0, 1.0, 9 * 7 * 3, dtype=np.float32).reshape(9, 7, 3)
    mean_ssim(x, x[::-1].copy(), np.full(11, 1 / 11, np.float32), True, 1)


kernel_cache.register(sys.modules[__name__], _warm_up)
