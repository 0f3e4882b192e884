"""GauHuman's loss region (train.py): L1 and the mask L2 over the pixels of the projected body
box, D-SSIM on that box's bounding rectangle."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from avatarkit.avatar.body_box import box_mask
from avatarkit.data.base import Frame
from avatarkit.engine.losses import LossConfig, ssim
from avatarkit.engine.trainer import Trainer
from builders import compose_run


def _case():
    K = np.array([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]], np.float32)
    w2c = np.eye(4, dtype=np.float32)  # turned, so the box projects to a hexagon, not its bounding rectangle
    w2c[:3, :3] = Rotation.from_euler("xy", [0.4, 0.7]).as_matrix()
    w2c[2, 3] = 3.0
    frame = Frame(None, None, K, w2c, 64, 64, 0, 0, "train")  # type: ignore[arg-type]
    vertices = torch.tensor([[-0.4, -0.9, -0.1], [0.4, 0.9, 0.2], [0.1, 0.2, 0.0]], dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    images = [torch.rand(64, 64, c, generator=g, dtype=torch.float64) for c in (3, 1, 3, 1)]  # rgb, alpha, gt, fg
    owner = SimpleNamespace(loss_cfg=LossConfig(l1=1.0, ssim=0.01, mask=0.1, body_box_margin=0.05),
                            settings=SimpleNamespace(image_scale=1.0))  # fmt: skip
    return owner, frame, SimpleNamespace(vertices=vertices[None]), images


def _terms(owner, frame, body_out, images):
    return Trainer._body_box_terms(owner, *images, frame, body_out)


def test_terms_are_gauhumans_written_out():
    owner, frame, body_out, (rgb, alpha, gt, fg) = _case()
    box = box_mask(body_out.vertices[0].numpy(), frame.K, frame.w2c, 64, 64, 0.05)
    assert 0 < box.sum() < box.size
    terms = _terms(owner, frame, body_out, [rgb, alpha, gt, fg])
    a, b = rgb.numpy()[box], gt.numpy()[box]  # l1_loss(image[bound_mask == 1], gt[bound_mask == 1])
    assert float(terms["l1"]) == pytest.approx(np.abs(a - b).mean(), rel=1e-12)
    m = 0.1 * ((alpha.numpy()[box] - fg.numpy()[box]) ** 2).mean()  # 0.1 * l2_loss(alpha[bound], mask[bound])
    assert float(terms["mask"]) == pytest.approx(m, rel=1e-12)
    ys, xs = np.nonzero(box)  # x, y, w, h = cv2.boundingRect(bound_mask)
    crop = slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1)
    assert float(terms["ssim"]) == pytest.approx(0.01 * (1 - float(ssim(rgb[crop], gt[crop]))), rel=1e-12)


def test_pixels_outside_the_box_do_not_count():
    owner, frame, body_out, images = _case()
    before = _terms(owner, frame, body_out, images)
    box = torch.from_numpy(box_mask(body_out.vertices[0].numpy(), frame.K, frame.w2c, 64, 64, 0.05))
    rows, cols = torch.where(box.any(1))[0], torch.where(box.any(0))[0]
    outside_rect = torch.ones(64, 64, dtype=torch.bool)
    outside_rect[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] = False
    changed = [img.clone() for img in images]
    changed[0][outside_rect] = 1 - changed[0][outside_rect]
    after = _terms(owner, frame, body_out, changed)
    assert all(float(after[k]) == float(before[k]) for k in before)
    in_rect_not_box = ~box & ~outside_rect
    assert bool(in_rect_not_box.any())
    changed = [img.clone() for img in images]
    changed[0][in_rect_not_box] = 1 - changed[0][in_rect_not_box]
    after = _terms(owner, frame, body_out, changed)
    assert float(after["l1"]) == float(before["l1"]) and float(after["ssim"]) != float(before["ssim"])


def test_gauhuman_takes_its_losses_in_the_body_box():
    assert compose_run(["method=gauhuman"])["loss"]["body_box_margin"] == 0.05
