"""The fused L1 + SSIM kernels against the PyTorch path they replace: values, gradients, thread count."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from avatarkit.engine import losses, ssim_kernel
from avatarkit.engine.losses import _window, ssim, ssim_torch
from avatarkit.numba_runtime import cache as kernel_cache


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

    def weighted(a):
        l1, s = losses.l1_and_ssim(a, gt)
        return 0.8 * l1 - 0.3 * s

    assert torch.autograd.gradcheck(weighted, (pred,))


def test_results_do_not_depend_on_the_thread_count():
    pred, gt = pair(100, 70, dtype=torch.float32, seed=3)
    x, y, taps = pred.numpy(), gt.numpy(), _window(11, 1.5, torch.float32).numpy()
    runs = []
    for threads in (1, 2, 3):
        l1, s, partials = ssim_kernel.l1_and_ssim(x, y, taps, True, threads)
        runs.append((l1, s, ssim_kernel.l1_and_ssim_grad(x, y, taps, partials, 0.8, -0.2, threads)))
    for l1, s, grad in runs[1:]:
        assert (l1, s) == runs[0][:2]
        assert np.array_equal(grad, runs[0][2])


@pytest.mark.parametrize("mask_normalised", [False, True])
def test_photometric_terms_and_gradient_match_the_pytorch_path(mask_normalised):
    pred, gt = pair(37, 29, seed=6)
    pred[:4] = gt[:4]  # ties: |·|'s gradient is 0 there, as autograd's
    mask = (torch.rand(37, 29, 1, generator=torch.Generator().manual_seed(7)) > 0.5).double()
    a = pred.clone().requires_grad_()
    terms = losses.photometric(losses.LossConfig(l1=0.8, ssim=0.2, mask_normalised=mask_normalised), a, gt, mask)
    sum(terms.values()).backward()
    ref = pred.clone().requires_grad_()
    error, share = (ref - gt).abs(), mask.sum() / (37 * 29) if mask_normalised else 1.0
    ref_terms = {"l1": 0.8 * (error.sum() / mask.sum() if mask_normalised else error.mean()),
                 "ssim": 0.2 * (1 - ssim_torch(ref, gt)) * share}  # fmt: skip
    sum(ref_terms.values()).backward()
    for k in ("l1", "ssim"):
        assert float(terms[k].detach()) == pytest.approx(float(ref_terms[k].detach()), rel=1e-12)
    torch.testing.assert_close(a.grad, ref.grad, rtol=1e-9, atol=1e-12 * float(ref.grad.abs().max()))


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
    assert type(ssim(pred.requires_grad_(), gt).grad_fn).__name__ == "FusedL1SSIMBackward"
    half = ssim(pred.detach().bfloat16().requires_grad_(), gt.bfloat16())
    assert half.dtype == torch.bfloat16 and type(half.grad_fn).__name__ != "FusedL1SSIMBackward"
    # A target that requires grad gets its gradient from autograd.
    target = gt.clone().requires_grad_()
    ssim(pred, target).backward()
    assert target.grad is not None and target.grad.abs().sum() > 0


def test_the_kernel_cache_covers_the_ssim_kernels():
    listed = kernel_cache.kernels()
    assert all(any(k is w for k in listed) for w in (ssim_kernel.forward_worker, ssim_kernel.backward_worker))
