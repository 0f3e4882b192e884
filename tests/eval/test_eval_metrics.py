"""PSNR and SSIM variants against scikit-image and explicit reference computations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from avatarkit.avatar.body_box import box_mask
from avatarkit.errors import AvatarkitError
from avatarkit.eval import metrics

from eval_images import photo_pair, subject_pair


def _pairs():
    a = photo_pair("astronaut", (72, 96))
    b = photo_pair("chelsea", (50, 61), seed=3)
    pred, gt, _ = subject_pair()
    return [a, b, (pred, gt), tuple(metrics.quantize(x) for x in a)]


def ssim_3dgs_reference(a: np.ndarray, b: np.ndarray) -> float:
    """3DGS's ``ssim``: 11×11 Gaussian σ=1.5, zero padding, mean over every pixel and channel."""
    x = np.arange(11) - 5
    g = np.exp(-(x**2) / (2 * 1.5**2))
    w = np.outer(g, g) / np.outer(g, g).sum()
    f = lambda z: np.stack([ndimage.correlate(z[..., c], w, mode="constant", cval=0.0) for c in range(3)], -1)  # noqa: E731
    mu_a, mu_b = f(a), f(b)
    saa, sbb, sab = f(a * a) - mu_a**2, f(b * b) - mu_b**2, f(a * b) - mu_a * mu_b
    c1, c2 = 0.01**2, 0.03**2
    return float((((2 * mu_a * mu_b + c1) * (2 * sab + c2)) / ((mu_a**2 + mu_b**2 + c1) * (saa + sbb + c2))).mean())


@pytest.mark.parametrize("i", range(4))
def test_ssim_matches_scikit_image_gaussian(i):
    pred, gt = _pairs()[i]
    ref = structural_similarity(pred, gt, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                data_range=1.0, channel_axis=-1)  # fmt: skip
    assert metrics.ssim(pred, gt, "skimage") == pytest.approx(ref, abs=1e-4)
    assert abs(metrics.ssim(pred, gt, "skimage") - ref) < 1e-10  # in fact equal to float64 rounding


@pytest.mark.parametrize("i", range(4))
def test_ssim_uniform_matches_scikit_image_defaults(i):
    pred, gt = _pairs()[i]
    ref = structural_similarity(pred, gt, data_range=1.0, channel_axis=-1)  # 7×7 box, sample covariance
    assert metrics.ssim(pred, gt, "skimage_uniform") == pytest.approx(ref, abs=1e-4)


@pytest.mark.parametrize("i", range(4))
def test_ssim_3dgs_matches_zero_padded_reference(i):
    pred, gt = _pairs()[i]
    assert metrics.ssim(pred, gt, "3dgs") == pytest.approx(ssim_3dgs_reference(pred, gt), abs=1e-10)


def test_ssim_variants_differ_and_identity_is_one():
    pred, gt = _pairs()[0]
    values = {v: metrics.ssim(pred, gt, v) for v in metrics.SSIM_VARIANTS}
    assert len({round(v, 4) for v in values.values()}) == 3, values  # the variants give other numbers
    for v in metrics.SSIM_VARIANTS:
        assert metrics.ssim(gt, gt, v) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("i", range(4))
def test_psnr_matches_scikit_image_and_the_per_channel_formula(i):
    pred, gt = _pairs()[i]
    assert metrics.psnr(pred, gt, "image") == pytest.approx(peak_signal_noise_ratio(gt, pred, data_range=1.0), abs=1e-9)
    per_channel = [peak_signal_noise_ratio(gt[..., c], pred[..., c], data_range=1.0) for c in range(3)]
    assert metrics.psnr(pred, gt, "channel_mean") == pytest.approx(np.mean(per_channel), abs=1e-9)
    assert metrics.psnr(gt, gt) == float("inf")


def test_quantize_is_a_png_round_trip():
    pred, _ = _pairs()[0]
    q = metrics.quantize(pred)
    assert np.array_equal(q * 255, np.round(q * 255)) and np.abs(q - pred).max() <= 0.5 / 255 + 1e-12


def test_bad_variants_and_tiny_images_are_refused():
    pred, gt = _pairs()[0]
    with pytest.raises(AvatarkitError, match="ssim variant 'msssim'"):
        metrics.ssim(pred, gt, "msssim")
    with pytest.raises(AvatarkitError, match="psnr variant"):
        metrics.psnr(pred, gt, "luma")
    with pytest.raises(AvatarkitError, match="at least 11 pixels"):
        metrics.ssim(pred[:8], gt[:8])


def test_mask_bbox_inclusive_and_exclusive():
    mask = np.zeros((10, 12))
    mask[2:6, 3:9] = 0.4
    assert metrics.mask_bbox(mask) == (2, 6, 3, 9)
    assert metrics.mask_bbox(mask, inclusive=False) == (2, 5, 3, 8)  # HUGS drops the last row and column
    assert metrics.mask_bbox(np.zeros((4, 4))) is None


def test_box_mask_covers_the_projected_box_and_nothing_far_from_it():
    rng = np.random.default_rng(0)
    verts = rng.uniform([-0.3, -0.8, -0.2], [0.3, 0.8, 0.2], (500, 3))
    K = np.array([[60.0, 0, 32], [0, 60.0, 40], [0, 0, 1]])
    w2c = np.eye(4)
    w2c[:3, 3] = [0.05, 0.0, 3.0]
    m = box_mask(verts, K, w2c, 64, 80, margin=0.05)
    lo, hi = verts.min(0) - 0.05, verts.max(0) + 0.05
    # Every pixel centre that a point inside the box projects to is covered.
    inside = rng.uniform(lo, hi, (2000, 3)) @ w2c[:3, :3].T + w2c[:3, 3]
    uv = inside @ K.T
    px = np.floor(uv[:, :2] / uv[:, 2:]).astype(int)
    ok = (px[:, 0] >= 0) & (px[:, 0] < 64) & (px[:, 1] >= 0) & (px[:, 1] < 80)
    assert m[px[ok, 1], px[ok, 0]].mean() > 0.99
    # Pixels beyond the projected corners' extent (plus a pixel of rounding) are not.
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cuv = (corners @ w2c[:3, :3].T + w2c[:3, 3]) @ K.T
    cuv = cuv[:, :2] / cuv[:, 2:]
    cols, rows = np.nonzero(m.T)
    assert cols.min() >= np.floor(cuv[:, 0].min()) - 1 and cols.max() <= np.ceil(cuv[:, 0].max()) + 1
    assert rows.min() >= np.floor(cuv[:, 1].min()) - 1 and rows.max() <= np.ceil(cuv[:, 1].max()) + 1
    assert 0.05 < m.mean() < 0.5  # about 15 × 40 pixels of 64 × 80


def test_box_mask_covers_exactly_the_pixels_its_projected_corners_fall_on():
    # A flat box facing the camera: x in [-0.25, 0.25], y in [-0.15, 0.15] at z = 1, f = 10,
    # principal point (8, 8): corners at pixel edges 5.5..10.5 and 6.5..9.5, i.e. on the
    # centres of columns 5..10 and rows 6..9.
    vertices = np.array([[x, y, 1.0] for x in (-0.25, 0.25) for y in (-0.15, 0.15)])
    K = np.array([[10.0, 0, 8], [0, 10.0, 8], [0, 0, 1]])
    mask = box_mask(vertices, K, np.eye(4), 16, 16, margin=0.0)
    expected = np.zeros((16, 16), bool)
    expected[6:10, 5:11] = True
    np.testing.assert_array_equal(mask, expected)
