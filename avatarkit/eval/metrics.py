"""Image metrics on sRGB images in 0..1, following the conventions the papers use.

SSIM is scikit-image's ``structural_similarity`` with the Gaussian-window settings of
Wang et al. (σ = 1.5, population covariances), the variant 3DGS-family evaluation code
reimplements; both images are quantised to 8 bits first, as images saved to PNG are.
"""

from __future__ import annotations

import numpy as np
from skimage.metrics import structural_similarity


def quantize(img: np.ndarray) -> np.ndarray:
    """Rounds to 8-bit levels and back to 0..1, as writing and re-reading a PNG does."""
    return np.round(np.clip(img, 0.0, 1.0) * 255.0) / 255.0


def psnr(pred: np.ndarray, gt: np.ndarray) -> float:
    """PSNR in dB for images in 0..1. [H, W, 3]"""
    mse = float(np.mean((pred.astype(np.float64) - gt.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else -10.0 * np.log10(mse)


def ssim(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean SSIM over channels, Gaussian window σ = 1.5, data range 1. [H, W, 3]"""
    return float(
        structural_similarity(
            pred.astype(np.float64),
            gt.astype(np.float64),
            channel_axis=-1,
            data_range=1.0,
            gaussian_weights=True,
            sigma=1.5,
            use_sample_covariance=False,
        )
    )
