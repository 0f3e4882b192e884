"""Photometric losses and the per-method regularisers."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from avatarkit.engine.ssim_kernel import FusedL1SSIM


@dataclass(frozen=True)
class LossConfig:
    """Weights of every term; a zero weight skips the term."""

    l1: float = 0.8
    ssim: float = 0.2
    mask_normalised: bool = False  # HUGS: L1 summed over the image ÷ the mask's sum; D-SSIM × the mask's area
    box_crop_pad: int = 0  # GART: > 0 computes the losses on the mask's bounding box grown by this many pixels
    xyz_local: float = 0.0  # GaussianAvatars: mean relu(|μ_local| - threshold), visible only
    xyz_local_threshold: float = 1.0
    scale_local: float = 0.0  # GaussianAvatars: mean relu(exp(s_local) - threshold), visible only
    scale_local_threshold: float = 0.6
    mask: float = 0.0  # GauHuman: λ·mean((alpha - mask)²)
    # GauHuman: > 0 takes L1 and the mask term inside the projected box of the posed body grown by
    # this many metres, D-SSIM on that box's bounding rectangle
    body_box_margin: float = 0.0


@functools.lru_cache(maxsize=8)
def _window(size: int, sigma: float, dtype: torch.dtype) -> Tensor:
    """The normalised 1-D Gaussian window, computed in float64 whatever ``dtype``. [size]"""
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2  # cpu: built once, moved by the caller
    taps = torch.exp(-(x**2) / (2 * sigma**2))
    return (taps / taps.sum()).to(dtype)


@functools.lru_cache(maxsize=8)
def _blur_matrix(n: int, size: int, sigma: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    """1-D Gaussian filtering of length-``n`` signals with zero padding, as a banded matrix. [n, n]"""
    taps = _window(size, sigma, torch.float64)
    i = torch.arange(n)  # cpu: built once in float64, moved to ``device`` below
    offset = i[None, :] - i[:, None] + size // 2  # [n, n] tap index of input j for output i
    inside = (offset >= 0) & (offset < size)
    return torch.where(inside, taps[offset.clamp(0, size - 1)], 0.0).to(dtype=dtype, device=device)


def _fused(a: Tensor, b: Tensor, size: int) -> bool:
    """Whether the numba kernels take these images: float32/float64 on the CPU, an odd window
    (its own transpose), and no gradient wanted for the target (they give the prediction's only)."""
    on_cpu = a.device.type == "cpu" and b.device.type == "cpu"
    kernel_dtype = a.dtype in (torch.float32, torch.float64) and b.dtype == a.dtype
    return on_cpu and kernel_dtype and size % 2 == 1 and not (b.requires_grad and torch.is_grad_enabled())


def l1_and_ssim(a: Tensor, b: Tensor, size: int = 11, sigma: float = 1.5) -> tuple[Tensor, Tensor]:
    """Mean absolute error and mean SSIM (as :func:`ssim`), fused in one kernel where :func:`ssim` fuses.

    Args:
        a, b: images in 0..1. [H, W, C]

    Returns:
        Scalars mean |a − b| and mean SSIM.
    """
    if not _fused(a, b, size):
        return (a - b).abs().mean(), ssim_torch(a, b, size, sigma)
    return FusedL1SSIM.apply(a, b, _window(size, sigma, a.dtype), a.requires_grad and torch.is_grad_enabled())


def ssim(a: Tensor, b: Tensor, size: int = 11, sigma: float = 1.5) -> Tensor:
    """Mean SSIM with a Gaussian window (the 3DGS training loss's variant, zero padding).

    float32 and float64 CPU images go through the fused numba kernels
    (:mod:`avatarkit.engine.ssim_kernel`), differentiable w.r.t. ``a``; anything else
    (CUDA, other dtypes, an even window, a target that requires grad) through
    :func:`ssim_torch`, the reference.

    Args:
        a, b: images in 0..1. [H, W, C]

    Returns:
        Scalar mean SSIM.
    """
    if not _fused(a, b, size):
        return ssim_torch(a, b, size, sigma)
    return l1_and_ssim(a, b, size, sigma)[1]


def ssim_torch(a: Tensor, b: Tensor, size: int = 11, sigma: float = 1.5) -> Tensor:
    """Mean SSIM with a Gaussian window (the 3DGS training loss's variant, zero padding), in PyTorch.

    The window is separable, so the five local moments are filtered together by two
    matrix products with banded blur matrices: far faster on CPU than 2-D convolutions.

    Args:
        a, b: images in 0..1. [H, W, C]

    Returns:
        Scalar mean SSIM.
    """
    H, W, _ = a.shape
    x, y = a.permute(2, 0, 1), b.permute(2, 0, 1)  # [C, H, W]
    stack = torch.cat([x, y, x * x, y * y, x * y])  # [5C, H, W]
    Gh = _blur_matrix(H, size, sigma, a.dtype, a.device)  # [H, H]
    Gw = _blur_matrix(W, size, sigma, a.dtype, a.device)  # [W, W]
    m = Gh @ stack @ Gw.T  # [5C, H, W]
    mu_x, mu_y, xx, yy, xy = m.chunk(5)  # [C, H, W] each
    sxx, syy, sxy = xx - mu_x**2, yy - mu_y**2, xy - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2))
    return s.mean()


def psnr(a: Tensor, b: Tensor) -> Tensor:
    mse = ((a - b) ** 2).mean()
    return -10 * torch.log10(mse.clamp_min(1e-12))


def photometric(cfg: LossConfig, pred: Tensor, gt: Tensor, mask: Tensor | None = None) -> dict[str, Tensor]:
    """Weighted L1 and D-SSIM terms.

    With ``cfg.mask_normalised`` (HUGS's human mode) the L1 is the absolute error summed
    over every pixel and channel divided by the mask's sum (at least one pixel), and the
    D-SSIM is multiplied by the mask's share of the image; the mask weighs, it does not select.

    Args:
        pred, gt: images. [H, W, 3]
        mask: foreground in 0..1, needed with ``mask_normalised``. [H, W, 1]
    """
    terms = {}
    area = None
    if cfg.mask_normalised:
        assert mask is not None, "mask_normalised needs the mask"
        area = mask.sum().clamp_min(1.0)
    if cfg.l1 and cfg.ssim:
        mae, s = l1_and_ssim(pred, gt)  # on the CPU, one kernel for both and their gradient
    else:
        mae = (pred - gt).abs().mean() if cfg.l1 else None
        s = ssim(pred, gt) if cfg.ssim else None
    if cfg.l1:
        terms["l1"] = cfg.l1 * (mae if area is None else mae * pred.numel() / area)
    if cfg.ssim:
        d_ssim = 1 - s
        terms["ssim"] = cfg.ssim * (d_ssim if area is None else d_ssim * area / (pred.shape[0] * pred.shape[1]))
    return terms


def mask_box(mask: Tensor, pad: int) -> tuple[slice, slice]:
    """GART's loss crop: rows and columns of the mask's bounding box, grown by ``pad`` pixels
    and clipped to the image, the far edges exclusive (``[ymin − pad, ymax + pad)``); the whole
    image where the mask is empty.

    Args:
        mask: foreground in 0..1. [H, W]
        pad: pixels added on each side.
    """
    rows, cols = torch.where(mask.sum(1) > 0)[0], torch.where(mask.sum(0) > 0)[0]
    if len(rows) == 0:
        return slice(None), slice(None)
    H, W = mask.shape
    y0, y1 = max(0, int(rows.min()) - pad), min(H, int(rows.max()) + pad)
    x0, x1 = max(0, int(cols.min()) - pad), min(W, int(cols.max()) + pad)
    return slice(y0, y1), slice(x0, x1)


def local_regularisers(cfg: LossConfig, means: Tensor, log_scales: Tensor, visible: Tensor) -> dict[str, Tensor]:
    """GaussianAvatars' position and scale terms on face-local parameters, over the Gaussians
    of this render only (its ``visibility_filter``).

    Args:
        means: local offsets in units of the face scale. [N, 3]
        log_scales: local log-scales. [N, 3]
        visible: Gaussians seen in this render. [N] bool
    """
    terms = {}
    if cfg.xyz_local and visible.any():
        terms["xyz_local"] = cfg.xyz_local * F.relu(means[visible].norm(dim=-1) - cfg.xyz_local_threshold).mean()
    if cfg.scale_local and visible.any():
        s = F.relu(log_scales[visible].exp() - cfg.scale_local_threshold)  # [M, 3]
        terms["scale_local"] = cfg.scale_local * s.norm(dim=-1).mean()
    return terms
