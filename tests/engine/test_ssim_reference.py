"""The training SSIM against references outside avatarkit.

The numba kernel and the PyTorch path share ``losses._window``, so comparing them with each
other (test_ssim_kernel.py) cannot see a wrong window. Here both are compared with

* scikit-image's ``structural_similarity`` (Gaussian weights, σ = 1.5, population covariance,
  data range 1): its filter truncates at 3.5σ, an 11-tap window like 3DGS's; it pads by
  reflection and averages the map without its (11 − 1)/2 = 5-pixel border. Padding both
  images with 5 pixels of zeros first makes the map it averages exactly the original pixels,
  each filtered over the zeros beyond the image: 3DGS's zero-padded "same" SSIM;
* a 3DGS-style SSIM written out here in numpy/scipy (``gaussian`` and ``create_window`` of
  3DGS's utils/loss_utils.py: 11 taps exp(−(x − 5)²/(2σ²)) normalised, the 2-D window their
  outer product, convolution with zero padding of 5, C1 = 0.01², C2 = 0.03²), itself checked
  against scikit-image on the interior of the map;

and the gradient w.r.t. the prediction with a central finite difference of that reference.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import ndimage
from skimage.metrics import structural_similarity

from avatarkit.engine import losses
from avatarkit.engine.losses import l1_and_ssim, ssim, ssim_torch

RADIUS = 5  # 11 taps


def window_1d(size=11, sigma=1.5):
    taps = np.array([math.exp(-((x - size // 2) ** 2) / (2 * sigma**2)) for x in range(size)])
    return taps / taps.sum()


def ssim_map_3dgs(x, y):
    """3DGS's training SSIM map, per pixel and channel, in float64 numpy. x, y: [H, W, C]"""
    g = window_1d()
    w2 = np.outer(g, g)  # [11, 11]

    def blur(img):  # zero-padded 'same' 2-D filtering, per channel (the window is symmetric)
        return np.stack([ndimage.correlate(img[..., c], w2, mode="constant", cval=0.0)
                         for c in range(img.shape[-1])], -1)  # fmt: skip

    mu_x, mu_y = blur(x), blur(y)
    s_xx = blur(x * x) - mu_x**2
    s_yy = blur(y * y) - mu_y**2
    s_xy = blur(x * y) - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    return ((2 * mu_x * mu_y + c1) * (2 * s_xy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (s_xx + s_yy + c2))


def ssim_3dgs(x, y):
    return float(ssim_map_3dgs(x, y).mean())


def skimage_zero_padded(x, y):
    """scikit-image's mean SSIM of the images padded by 5 zero pixels: over the original pixels only."""
    pad = ((RADIUS, RADIUS), (RADIUS, RADIUS), (0, 0))
    return structural_similarity(np.pad(x, pad), np.pad(y, pad), gaussian_weights=True, sigma=1.5,
                                 use_sample_covariance=False, data_range=1.0, channel_axis=-1)  # fmt: skip


def images(H, W, C=3, seed=0, smooth=False):
    """A prediction and a target in 0..1, float64 numpy. [H, W, C] each"""
    rng = np.random.default_rng(seed)
    gt = rng.random((H, W, C))
    if smooth:  # natural-image-like: low-frequency content, where the window's width matters most
        gt = ndimage.gaussian_filter(gt, (2, 2, 0))
        gt = (gt - gt.min()) / (gt.max() - gt.min())
    pred = np.clip(gt + 0.15 * rng.standard_normal((H, W, C)), 0, 1)
    return pred, gt


# 7×5: smaller than the window; 70 rows span three of the kernel's row bands.
SIZES = [(24, 20, 3, False), (7, 5, 3, False), (40, 33, 3, True), (70, 45, 1, True)]
IDS = [f"{h}x{w}x{c}{'-smooth' if s else ''}" for h, w, c, s in SIZES]


def test_the_numpy_reference_is_skimage_on_the_interior_and_with_zero_borders():
    x, y = images(40, 33, smooth=True)
    full = structural_similarity(x, y, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                 data_range=1.0, channel_axis=-1, full=True)[1]  # fmt: skip
    r = RADIUS
    np.testing.assert_allclose(ssim_map_3dgs(x, y)[r:-r, r:-r], full[r:-r, r:-r], rtol=0, atol=1e-12)
    assert ssim_3dgs(x, y) == pytest.approx(skimage_zero_padded(x, y), abs=1e-12)


def avatarkit_paths(pred, gt, dtype):
    """avatarkit's mean SSIM by each public entry and path: (name, value, took the kernel)."""
    a, b = torch.from_numpy(pred).to(dtype), torch.from_numpy(gt).to(dtype)
    b_grad = b.clone().requires_grad_()  # a target that wants a gradient: the PyTorch path
    return [
        ("ssim kernel", float(ssim(a, b)), losses._fused(a, b, 11)),
        ("l1_and_ssim kernel", float(l1_and_ssim(a, b)[1]), losses._fused(a, b, 11)),
        ("ssim torch path", float(ssim(a, b_grad).detach()), losses._fused(a, b_grad, 11)),
        ("l1_and_ssim torch path", float(l1_and_ssim(a, b_grad)[1].detach()), losses._fused(a, b_grad, 11)),
        ("ssim_torch", float(ssim_torch(a, b)), False),
    ]


@pytest.mark.parametrize("H, W, C, smooth", SIZES, ids=IDS)
def test_float64_ssim_of_both_paths_matches_skimage_and_the_3dgs_formula(H, W, C, smooth):
    pred, gt = images(H, W, C, seed=H, smooth=smooth)
    sk, ref = skimage_zero_padded(pred, gt), ssim_3dgs(pred, gt)
    assert sk == pytest.approx(ref, abs=1e-12)
    got = avatarkit_paths(pred, gt, torch.float64)
    assert [kernel for _, _, kernel in got] == [True, True, False, False, False]  # both paths are covered
    for name, value, _ in got:
        assert abs(value - sk) < 1e-9, f"{name}: {value} vs skimage {sk}"
        assert abs(value - ref) < 1e-9, f"{name}: {value} vs the 3DGS formula {ref}"


@pytest.mark.parametrize("H, W, C, smooth", SIZES[:3], ids=IDS[:3])
def test_float32_ssim_of_both_paths_matches_skimage(H, W, C, smooth):
    # float32 moments (E[x²] − μ² cancels): ~2e-7 off on the mean here; 2e-6 covers their rounding
    pred, gt = images(H, W, C, seed=H + 1, smooth=smooth)
    sk = skimage_zero_padded(pred, gt)
    got = avatarkit_paths(pred, gt, torch.float32)
    assert [kernel for _, _, kernel in got] == [True, True, False, False, False]
    for name, value, _ in got:
        assert abs(value - sk) < 2e-6, f"{name}: {value} vs skimage {sk}"


def finite_difference(pred, gt, pixels, h=1e-6):
    """Central differences of the 3DGS-formula mean SSIM w.r.t. pred at (row, col, channel) pixels."""
    out = []
    for p in pixels:
        up, down = pred.copy(), pred.copy()
        up[p] += h
        down[p] -= h
        out.append((ssim_3dgs(up, gt) - ssim_3dgs(down, gt)) / (2 * h))
    return np.array(out)


@pytest.mark.parametrize("path", ["kernel", "torch"])
@pytest.mark.parametrize("H, W, C, smooth", [SIZES[0], SIZES[2]], ids=[IDS[0], IDS[2]])
def test_gradient_matches_a_finite_difference_of_the_3dgs_formula(H, W, C, smooth, path):
    pred, gt = images(H, W, C, seed=H + 2, smooth=smooth)
    # corners, edges (windows over the zero padding) and interior pixels
    pixels = [(0, 0, 0), (H - 1, W - 1, 2), (0, W // 2, 1), (H // 2, 0, 2), (H // 2, W // 2, 0),
              (3, 4, 1), (H - 3, 7, 0), (H // 3, W - 6, 2)]  # fmt: skip
    fd = finite_difference(pred, gt, pixels)
    a = torch.from_numpy(pred).clone().requires_grad_()
    b = torch.from_numpy(gt).clone()
    if path == "torch":
        b.requires_grad_()
    assert losses._fused(a, b, 11) == (path == "kernel")
    ssim(a, b).backward()
    got = np.array([float(a.grad[p]) for p in pixels])
    # step 1e-6 in float64: truncation ~h², rounding ~1e-16/h of an O(1) mean, so ≲1e-9 absolute
    # against gradients of 1e-5..1e-3 (one pixel of a mean over H·W·C values)
    np.testing.assert_allclose(got, fd, rtol=1e-5, atol=1e-9)
    assert np.abs(fd).min() > 1e-7  # the pixels carry gradient
