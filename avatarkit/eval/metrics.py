"""Image metrics on sRGB images in 0..1, in the variants the papers' evaluation code uses.

Every function takes ``[H, W, 3]`` float arrays (or tensors) and works in float64.

PSNR comes in two reductions:

- ``image``: one MSE over every pixel and channel (nerfbaselines, torchmetrics, 3DGS's
  ``metrics.py`` on a batched ``[1, 3, H, W]`` tensor).
- ``channel_mean``: the mean of the three per-channel PSNRs, what 3DGS's ``psnr`` returns
  for an unbatched ``[3, H, W]`` tensor followed by ``.mean()`` (HUGS, GauHuman).

SSIM (Wang et al. 2004, K1 = 0.01, K2 = 0.03, data range 1) comes in three variants:

- ``skimage``: scikit-image's ``structural_similarity(gaussian_weights=True, sigma=1.5,
  use_sample_covariance=False, data_range=1, channel_axis=-1)``: an 11-tap Gaussian
  window, averaged over the pixels whose window lies inside the image. torchmetrics'
  SSIM and nerfbaselines' dm_pix port give the same number (they also average only the
  valid region).
- ``3dgs``: the 3DGS ``ssim`` (GaussianAvatars, HUGS, GauHuman): the same window applied
  with zero padding, averaged over the whole image, borders included.
- ``skimage_uniform``: scikit-image's defaults (7×7 uniform window, sample covariance), as
  InstantNVR-style evaluation calls ``structural_similarity(pred, gt, channel_axis=2)``.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from torch import Tensor

from avatarkit.errors import AvatarkitError

PSNR_VARIANTS = ("image", "channel_mean")
SSIM_VARIANTS = ("skimage", "3dgs", "skimage_uniform")


def quantize(img: np.ndarray) -> np.ndarray:
    """Rounds to 8-bit levels and back to 0..1, as writing and re-reading a PNG does."""
    return np.round(np.clip(img, 0.0, 1.0) * 255.0) / 255.0


def _as64(img) -> Tensor:
    return torch.as_tensor(np.asarray(img), dtype=torch.float64)  # cpu: metrics of numpy images, in float64 on the CPU


def psnr(pred: np.ndarray, gt: np.ndarray, variant: str = "image") -> float:
    """PSNR in dB for images in 0..1 (inf for identical images).

    Args:
        pred, gt: images. [H, W, C]
        variant: "image" (one MSE) or "channel_mean" (mean of per-channel PSNRs).
    """
    diff2 = (_as64(pred) - _as64(gt)) ** 2  # [H, W, C]
    if variant == "image":
        mses = diff2.mean().reshape(1)
    elif variant == "channel_mean":
        mses = diff2.reshape(-1, diff2.shape[-1]).mean(0)  # [C]
    else:
        raise AvatarkitError(f"psnr variant '{variant}': expected one of {list(PSNR_VARIANTS)}")
    if bool((mses == 0).any()):
        return float("inf")
    return float((-10.0 * torch.log10(mses)).mean())


@functools.lru_cache(maxsize=32)
def _filter_matrix(n: int, kind: str, mode: str) -> Tensor:
    """1-D window filtering of length-``n`` signals as a matrix. [n_out, n]

    ``kind`` "gaussian" is the 11-tap σ = 1.5 window (scikit-image's truncate 3.5),
    "uniform7" the 7-tap box. ``mode`` "valid" keeps outputs whose window lies inside the
    signal; "zero" keeps all n, treating samples outside as zeros.
    """
    if kind == "gaussian":
        x = torch.arange(-5, 6, dtype=torch.float64)  # cpu: metrics of numpy images, in float64 on the CPU
        taps = torch.exp(-0.5 * (x / 1.5) ** 2)
        taps = taps / taps.sum()
    else:
        taps = torch.full((7,), 1.0 / 7.0, dtype=torch.float64)  # cpu: metrics of numpy images, in float64 on the CPU
    size, half = len(taps), len(taps) // 2
    if n < size:
        raise AvatarkitError(f"SSIM needs images at least {size} pixels wide and high, got a side of {n}")
    centres = torch.arange(half, n - half) if mode == "valid" else torch.arange(n)  # [n_out]; cpu: metrics of numpy images, in float64 on the CPU
    offset = torch.arange(n)[None, :] - centres[:, None] + half  # [n_out, n] tap index; cpu: metrics of numpy images, in float64 on the CPU
    inside = (offset >= 0) & (offset < size)
    return torch.where(inside, taps[offset.clamp(0, size - 1)], torch.zeros((), dtype=torch.float64))  # cpu: metrics of numpy images, in float64 on the CPU


def ssim(pred: np.ndarray, gt: np.ndarray, variant: str = "skimage") -> float:
    """Mean SSIM over pixels and channels, data range 1.

    Args:
        pred, gt: images in 0..1. [H, W, C]
        variant: "skimage", "3dgs" or "skimage_uniform" (see the module docstring).
    """
    if variant not in SSIM_VARIANTS:
        raise AvatarkitError(f"ssim variant '{variant}': expected one of {list(SSIM_VARIANTS)}")
    x, y = _as64(pred).permute(2, 0, 1), _as64(gt).permute(2, 0, 1)  # [C, H, W]
    H, W = x.shape[1:]
    kind = "uniform7" if variant == "skimage_uniform" else "gaussian"
    mode = "zero" if variant == "3dgs" else "valid"
    Gh, Gw = _filter_matrix(H, kind, mode), _filter_matrix(W, kind, mode)  # [H', H], [W', W]
    stack = torch.cat([x, y, x * x, y * y, x * y])  # [5C, H, W]
    mu_x, mu_y, xx, yy, xy = (Gh @ stack @ Gw.T).chunk(5)  # [C, H', W'] each
    cov_norm = 49.0 / 48.0 if variant == "skimage_uniform" else 1.0  # sample covariance
    vx, vy, vxy = cov_norm * (xx - mu_x**2), cov_norm * (yy - mu_y**2), cov_norm * (xy - mu_x * mu_y)
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mu_x * mu_y + c1) * (2 * vxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (vx + vy + c2))
    return float(s.mean())


def mask_bbox(mask: np.ndarray, inclusive: bool = True) -> tuple[int, int, int, int] | None:
    """Row and column bounds ``(r0, r1, c0, c1)`` of a mask's nonzero pixels, for ``[r0:r1, c0:c1]``.

    Args:
        mask: coverage in 0..1. [H, W]
        inclusive: True keeps the last foreground row and column; False drops them, as
            HUGS's crop ``img[:, ymin:ymax, xmin:xmax]`` does.

    Returns:
        The bounds, or None for an empty mask.
    """
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if len(rows) == 0:
        return None
    end = 1 if inclusive else 0
    return int(rows[0]), int(rows[-1]) + end, int(cols[0]), int(cols[-1]) + end
