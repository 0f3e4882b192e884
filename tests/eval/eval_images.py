"""Fixed image pairs for the metric tests: photographs shipped with scikit-image, degraded."""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from skimage import data


def photo_pair(which: str = "astronaut", size: tuple[int, int] = (72, 96), seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A ground truth crop and a 'render' of it: blurred, shifted, tinted and noisy. [H, W, 3] each"""
    img = {"astronaut": data.astronaut, "chelsea": data.chelsea}[which]().astype(np.float64) / 255.0
    H, W = size
    gt = img[100 : 100 + 3 * H : 3, 120 : 120 + 3 * W : 3]  # [H, W, 3]
    rng = np.random.default_rng(seed)
    pred = ndimage.gaussian_filter(gt, (0.8, 0.8, 0))
    pred = np.roll(pred, 1, axis=1) * np.array([1.02, 0.97, 1.0]) + 0.03 * rng.standard_normal(gt.shape)
    return np.clip(pred, 0, 1), gt


def subject_pair(size: tuple[int, int] = (64, 80), seed: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 'person' (an ellipse with texture) on a white background, a render of it, and its mask.

    Returns:
        pred [H, W, 3], gt [H, W, 3], soft mask [H, W] (antialiased edge).
    """
    H, W = size
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    r = np.sqrt(((y - H * 0.55) / (H * 0.35)) ** 2 + ((x - W * 0.45) / (W * 0.22)) ** 2)
    mask = np.clip((1.0 - r) * 6.0, 0.0, 1.0)  # [H, W]
    texture = 0.5 + 0.4 * np.stack([np.sin(x / 3), np.cos(y / 4), np.sin((x + y) / 5)], -1)
    gt = texture * mask[..., None] + (1 - mask[..., None])
    rng = np.random.default_rng(seed)
    pred_mask = np.roll(mask, 2, axis=0)
    pred = (texture * 0.95 + 0.02) * pred_mask[..., None] + (1 - pred_mask[..., None])
    pred = np.clip(pred + 0.02 * rng.standard_normal(gt.shape), 0, 1)
    pred[3:6, 60:70] = 0.2  # a floater in the background
    return pred, gt, mask
