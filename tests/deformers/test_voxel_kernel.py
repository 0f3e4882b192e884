"""GART's voxel lookup kernels against the PyTorch path they replace (``grid_sample``):
values, gradients w.r.t. positions and grids, float64 gradcheck, thread count."""

from __future__ import annotations

import pytest
import torch

from avatarkit.deformers import skinning_weights as sw
from avatarkit.deformers import voxel_kernel
from avatarkit.numba_runtime import cache as kernel_cache


def volumes(J, K, shape, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(J, *shape, generator=g, dtype=dtype)
    corr = (0.1 * torch.randn(J, *shape, generator=g, dtype=dtype)).requires_grad_(True)
    extra = (0.1 * torch.randn(K, *shape, generator=g, dtype=dtype)).requires_grad_(True)
    return base, corr, extra


def points(n, dtype, seed=1):
    """Inside the box, beyond it (border padding), and exactly on nodes and faces."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 3, generator=g, dtype=dtype) * 2.6 - 1.3
    u[:8] = torch.tensor([[-1, -1, -1], [1, 1, 1], [0, 0, 0], [1, -1, 0.5], [-1.0, 0.25, 1], [0.5, 0.5, 0.5],
                          [2, -2, 0], [-0.999, 0.999, -0.5]], dtype=dtype)  # fmt: skip
    return u.requires_grad_(True)


def run(fn, u, base, corr, extra, upstream):
    leaves = [t.detach().clone().requires_grad_(True) for t in (u, corr, extra)]
    out = fn(leaves[0], base, leaves[1], leaves[2])
    (out * upstream).sum().backward()
    return out.detach(), [t.grad for t in leaves]


# GART's 16×64×64 grid with 24 + 4 channels; a thin grid; one node along z; no extra channels.
CASES = [(24, 4, (16, 64, 64), 3000), (5, 2, (4, 6, 7), 500), (3, 1, (1, 5, 4), 200), (4, 0, (3, 3, 3), 300)]


@pytest.mark.parametrize("J, K, shape, n", CASES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_values_and_gradients_match_grid_sample(J, K, shape, n, dtype):
    base, corr, extra = volumes(J, K, shape, dtype)
    u = points(n, dtype)
    upstream = torch.randn(n, J + K, generator=torch.Generator().manual_seed(2), dtype=dtype)
    out, grads = run(voxel_kernel.VoxelLookup.apply, u, base, corr, extra, upstream)
    ref, ref_grads = run(lambda *a: sw.sample_volume(*a[1:], a[0]), u, base, corr, extra, upstream)
    tol = dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-10)
    assert out.dtype == dtype and out.shape == (n, J + K)
    torch.testing.assert_close(out, ref, **tol)
    for name, got, want in zip(("u", "correction", "extra"), grads, ref_grads):
        if want is None or want.numel() == 0:  # no extra channels: nothing to differentiate
            assert got is None or got.numel() == 0, name
            continue
        scale = max(1.0, float(want.abs().max()))
        torch.testing.assert_close(got, want, rtol=tol["rtol"], atol=tol["atol"] * scale, msg=name)
    # Clipped coordinates pass no gradient, as grid_sample's: the point at (2, -2, 0) is
    # beyond the box along x and y, the corner (1, 1, 1) sits on its border.
    assert (grads[0][6, :2] == 0).all() and (grads[0][1] == 0).all()


def test_gradcheck():
    base, corr, extra = volumes(3, 2, (3, 4, 5), torch.float64)
    g = torch.Generator().manual_seed(4)
    u = (torch.rand(40, 3, generator=g, dtype=torch.float64) * 1.8 - 0.9).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda *a: voxel_kernel.VoxelLookup.apply(a[0], base, *a[1:]), (u, corr, extra))


def test_results_do_not_depend_on_the_thread_count(monkeypatch):
    base, corr, extra = volumes(24, 4, (16, 64, 64), torch.float32)
    u = points(5000, torch.float32)
    upstream = torch.randn(5000, 28, generator=torch.Generator().manual_seed(5))
    runs = []
    for threads in (1, 2, 3):
        monkeypatch.setattr(voxel_kernel, "_threads", lambda values, t=threads: t)
        out, grads = run(voxel_kernel.VoxelLookup.apply, u, base, corr, extra, upstream)
        runs.append([out, *grads])
    for other in runs[1:]:
        for a, b in zip(runs[0], other):
            assert torch.equal(a, b)


def test_voxel_weights_use_the_kernel_on_the_cpu():
    """The module's result is the kernel's, equal to the grid_sample path."""
    verts = torch.rand(200, 3)
    W = torch.softmax(torch.randn(200, 6), -1)
    vw = sw.VoxelWeights(sw.VoxelWeights.Config(resolution=8, smoothing=1, latent_bones=2), verts, W)
    x = torch.rand(50, 3, requires_grad=True)
    got = vw(x)
    assert "VoxelLookup" in type(got.grad_fn).__name__
    with torch.no_grad():
        u = vw.bounds.normalise(x)
        torch.testing.assert_close(got, sw.sample_volume(vw.base, vw.correction, vw.extra, u), rtol=1e-5, atol=1e-6)


def test_the_kernel_cache_covers_the_voxel_kernels():
    listed = kernel_cache.kernels()
    workers = (voxel_kernel.pack_worker, voxel_kernel.unpack_worker, voxel_kernel.lookup_worker,
               voxel_kernel.backward_worker)  # fmt: skip
    assert all(any(k is w for k in listed) for w in workers)
