"""The fused SSIM kernel against the PyTorch path it replaces: values, gradients, thread count."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from avatarkit.engine import ssim_kernel
from avatarkit.engine.losses import _window, ssim, ssim_torch
from avatarkit.rasterizers import kernel_cache


def pair(H, W, C=3, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(H, W, C, generator=g, dtype=dtype)
    pred = (gt + 0.2 * torch.randn(H, W, C, generator=g, dtype=dtype)).clamp(0, 1)
    return pred, gt


def grads(fn, pred, gt):
    a = pred.clone().requires_grad_()
    value = fn(a, gt)
    value.backward()
    return value.detach(), a.grad


# 7×5 and 3×2 are smaller than the window; 70 rows span three row bands (BAND = 32).
SIZES = [(7, 5, 3), (3, 2, 1), (24, 20, 3), (70, 45, 3), (33, 96, 2)]


@pytest.mark.parametrize("H, W, C", SIZES)
def test_values_and_gradients_match_the_pytorch_path_in_float64(H, W, C):
    pred, gt = pair(H, W, C)
    value, grad = grads(ssim, pred, gt)
    ref_value, ref_grad = grads(ssim_torch, pred, gt)
    assert value.dtype == torch.float64
    assert float(value) == pytest.approx(float(ref_value), rel=1e-12)
    torch.testing.assert_close(grad, ref_grad, rtol=1e-9, atol=1e-12 * float(ref_grad.abs().max()))


@pytest.mark.parametrize("H, W", [(128, 128), (61, 97)])
def test_float32_matches_the_pytorch_path(H, W):
    pred, gt = pair(H, W, dtype=torch.float32, seed=1)
    value, grad = grads(ssim, pred, gt)
    ref_value, ref_grad = grads(ssim_torch, pred.double(), gt.double())
    f32_value, f32_grad = grads(ssim_torch, pred, gt)
    assert value.dtype == torch.float32
    assert float(value) == pytest.approx(float(ref_value), abs=2e-6)
    scale = float(ref_grad.abs().max())
    # Against float64, the kernel's float32 gradient errs no more than the PyTorch path's.
    kernel_err = float((grad.double() - ref_grad).abs().max()) / scale
    torch_err = float((f32_grad.double() - ref_grad).abs().max()) / scale
    assert kernel_err < max(2 * torch_err, 1e-5)


@pytest.mark.gradcheck
def test_gradcheck():
    pred, gt = pair(9, 7, 2, seed=2)
    assert torch.autograd.gradcheck(lambda a: ssim(a, gt), (pred.requires_grad_(),))


def test_results_do_not_depend_on_the_thread_count():
    pred, gt = pair(100, 70, dtype=torch.float32, seed=3)
    x, y, taps = pred.numpy(), gt.numpy(), _window(11, 1.5, torch.float32).numpy()
    runs = [ssim_kernel.mean_ssim(x, y, taps, True, threads) for threads in (1, 2, 3)]
    for mean, grad in runs[1:]:
        assert mean == runs[0][0]
        assert np.array_equal(grad, runs[0][1])


def test_cropped_views_and_no_grad():
    pred, gt = pair(40, 50, seed=4)
    crop = (slice(3, 30), slice(7, 41))  # GART's box crop: non-contiguous views
    big = pred.clone().requires_grad_()
    ssim(big[crop], gt[crop]).backward()
    _, ref = grads(ssim_torch, pred[crop], gt[crop])
    torch.testing.assert_close(big.grad[crop], ref, rtol=1e-9, atol=1e-15)
    assert not big.grad[:3].any()
    with torch.no_grad():
        assert float(ssim(big, gt)) == pytest.approx(float(ssim_torch(pred, gt)), rel=1e-12)


def test_other_inputs_take_the_pytorch_path():
    pred, gt = pair(12, 10, dtype=torch.float32, seed=5)
    assert type(ssim(pred.requires_grad_(), gt).grad_fn).__name__ == "FusedSSIMBackward"
    half = ssim(pred.detach().bfloat16().requires_grad_(), gt.bfloat16())
    assert half.dtype == torch.bfloat16 and type(half.grad_fn).__name__ != "FusedSSIMBackward"
    # A target that requires grad gets its gradient from autograd.
    target = gt.clone().requires_grad_()
    ssim(pred, target).backward()
    assert target.grad is not None and target.grad.abs().sum() > 0


def test_the_kernel_cache_covers_the_ssim_kernels():
    names = {k.py_func.__name__ for k in kernel_cache.kernels()}
    assert {"ssim_worker", "gradient_worker"} <= names
