"""Loss terms against the official formulas, transcribed here in float64 NumPy: HUGS's
mask-normalised L1 and area-weighted D-SSIM (hugs/losses/loss.py, utils.py), GaussianAvatars'
local regularisers (train.py), GART's bounding-box crop (utils/misc.py get_bbox)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from avatarkit.engine.losses import LossConfig, local_regularisers, mask_box, photometric, ssim
from avatarkit.engine.trainer import Trainer


def images(seed=0, H=24, W=20):
    g = torch.Generator().manual_seed(seed)
    pred, gt = torch.rand(H, W, 3, generator=g, dtype=torch.float64), torch.rand(H, W, 3, generator=g, dtype=torch.float64)
    mask = torch.zeros(H, W, 1, dtype=torch.float64)
    mask[5:17, 4:12] = 1.0
    mask[16, 11] = 0.5  # a soft edge pixel
    return pred, gt, mask


def test_hugs_l1_is_summed_over_the_image_and_divided_by_the_mask_sum():
    pred, gt, mask = images()
    cfg = LossConfig(l1=0.8, ssim=0.2, mask_normalised=True)
    terms = photometric(cfg, pred, gt, mask)
    # HUGS, human mode: images [3, H, W], mask [1, H, W]; l1_loss(pred, gt, mask) = |pred − gt|.sum() / mask.sum()
    p, t, m = pred.numpy().transpose(2, 0, 1), gt.numpy().transpose(2, 0, 1), mask.numpy().transpose(2, 0, 1)
    l1 = np.abs(p - t).sum() / m.sum()
    assert float(terms["l1"]) == pytest.approx(0.8 * l1, rel=1e-12)
    # loss_ssim = (1 − ssim) · mask.sum() / (H·W), weight 0.2
    d_ssim = 1.0 - float(ssim(pred, gt))
    assert float(terms["ssim"]) == pytest.approx(0.2 * d_ssim * m.sum() / (p.shape[1] * p.shape[2]), rel=1e-12)


def test_without_mask_normalisation_l1_is_the_image_mean():
    pred, gt, _ = images(1)
    terms = photometric(LossConfig(l1=1.0, ssim=0.0), pred, gt)
    assert float(terms["l1"]) == pytest.approx(np.abs(pred.numpy() - gt.numpy()).mean(), rel=1e-12)


def test_gaussianavatars_local_regularisers_cover_visible_gaussians_only():
    g = torch.Generator().manual_seed(2)
    xyz = torch.randn(40, 3, generator=g, dtype=torch.float64) * 1.5
    log_s = torch.randn(40, 3, generator=g, dtype=torch.float64) - 0.5
    visible = torch.rand(40, generator=g) > 0.4
    terms = local_regularisers(LossConfig(xyz_local=0.01, scale_local=1.0), xyz, log_s, visible)
    x, s, v = xyz.numpy(), log_s.numpy(), visible.numpy()
    # F.relu(_xyz[visibility_filter].norm(dim=1) - threshold_xyz).mean() * lambda_xyz
    xyz_term = np.maximum(np.linalg.norm(x[v], axis=1) - 1.0, 0).mean() * 0.01
    # F.relu(exp(_scaling[visibility_filter]) - threshold_scale).norm(dim=1).mean() * lambda_scale
    scale_term = np.linalg.norm(np.maximum(np.exp(s[v]) - 0.6, 0), axis=1).mean() * 1.0
    assert float(terms["xyz_local"]) == pytest.approx(xyz_term, rel=1e-12)
    assert float(terms["scale_local"]) == pytest.approx(scale_term, rel=1e-12)
    # Moving an invisible Gaussian far out changes nothing.
    xyz[~visible] *= 100
    assert float(local_regularisers(LossConfig(xyz_local=0.01), xyz, log_s, visible)["xyz_local"]) == pytest.approx(xyz_term)


def gart_bbox(mask, padding):
    """GART's get_bbox(mask, padding) -> (yl, yr, xl, xr), in NumPy."""
    xm, ym = mask.sum(axis=0) > 0, mask.sum(axis=1) > 0
    xl, xr = np.nonzero(xm)[0].min(), np.nonzero(xm)[0].max()
    yl, yr = np.nonzero(ym)[0].min(), np.nonzero(ym)[0].max()
    xl, xr = max(0, xl - padding), min(mask.shape[1], xr + padding)
    yl, yr = max(0, yl - padding), min(mask.shape[0], yr + padding)
    return yl, yr, xl, xr


@pytest.mark.parametrize("box, pad", [((10, 30, 8, 20), 20), ((0, 5, 3, 47), 4), ((12, 13, 40, 48), 0), ((5, 9, 5, 9), 2)])
def test_mask_box_is_garts_padded_bounding_box(box, pad):
    mask = np.zeros((40, 48))
    y0, y1, x0, x1 = box
    mask[y0:y1, x0:x1] = 1.0
    mask[y0, x0] = 0.3  # soft pixels count as inside
    rows, cols = mask_box(torch.from_numpy(mask), pad)
    yl, yr, xl, xr = gart_bbox(mask, pad)
    assert (rows.start, rows.stop, cols.start, cols.stop) == (yl, yr, xl, xr)


def test_an_empty_mask_crops_nothing():
    assert mask_box(torch.zeros(8, 8), 20) == (slice(None), slice(None))


def test_cropped_losses_ignore_pixels_outside_the_padded_box():
    pred, gt, mask = images(3, H=64, W=64)
    alpha = torch.rand(64, 64, 1, dtype=torch.float64)
    cfg = LossConfig(l1=1.0, ssim=0.1, mask=0.1, box_crop_pad=5)
    trainer = SimpleNamespace(loss_cfg=cfg)
    terms = Trainer._image_terms(trainer, pred, alpha, gt, mask, frame=None)
    rows, cols = slice(0, 21), slice(0, 16)  # mask rows 5..16, cols 4..11, grown by 5, far edge exclusive
    expected = photometric(cfg, pred[rows, cols], gt[rows, cols])
    assert float(terms["l1"]) == pytest.approx(float(expected["l1"]), rel=1e-12)
    assert float(terms["ssim"]) == pytest.approx(float(expected["ssim"]), rel=1e-12)
    assert float(terms["mask"]) == pytest.approx(0.1 * float((alpha[rows, cols] - mask[rows, cols]).pow(2).mean()))
    far = pred.clone()
    far[30:, 30:] = 0.0
    assert float(Trainer._image_terms(trainer, far, alpha, gt, mask, frame=None)["l1"]) == pytest.approx(float(terms["l1"]))
