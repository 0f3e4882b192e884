"""GART's k-NN std, voxel TV and magnitude, hand-written backward against the autograd chains
they replace.

The references are the formulas as the deformer computed them before (``values[idx].std(1)``,
``diff().abs().mean()`` and ``norm(dim=0).mean()``), in float64, values and gradients, with
ties: duplicate points, equal attributes (a zero std), equal neighbouring cells (a zero
difference) and zero cells (a zero norm).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from avatarkit.deformers import skinning_weights as sw
from avatarkit.deformers.neighbour_std import neighbour_std


def reference_std(values, idx):
    """The old path: advanced-indexing gather and ``Tensor.std`` over the neighbours. [M, C]"""
    return values[idx].std(1)


def reference_tv(volume):
    """The old path: autograd through ``diff``, ``abs`` and ``mean``. volume [C, D, H, W]"""
    return sum(volume.diff(dim=d).abs().mean() for d in (1, 2, 3)) / 3


def reference_magnitude(volume):
    """The old path: autograd through ``norm`` over the channels and ``mean``. volume [C, D, H, W]"""
    return volume.norm(dim=0).mean()


def values_and_grads(fn, x, weight):
    x = x.detach().clone().requires_grad_()
    out = fn(x)
    (out * weight).sum().backward()
    return out.detach(), x.grad


def points_with_ties(n, g):
    """Points on a coarse lattice, a quarter of them duplicated: many equidistant neighbours. [n, 3]"""
    x = torch.randint(0, 6, (n, 3), generator=g).double() * 0.1
    x[: n // 4] = x[n // 4 : 2 * (n // 4)]
    return x


@pytest.mark.parametrize("k", [2, 3, 6])
def test_neighbour_std_matches_gather_and_std(k):
    g = torch.Generator().manual_seed(0)
    x = points_with_ties(200, g)
    _, idx = cKDTree(x.numpy()).query(x.numpy(), k=k)
    idx = torch.as_tensor(idx)
    values = torch.randn(200, 7, generator=g, dtype=torch.float64)
    values[:, 3] = 0.5  # a constant attribute: every std zero, as opacity at initialisation
    values[50:100, 5] = values[50:100, 5].round()  # equal values in some neighbourhoods
    weight = torch.randn(200, 7, generator=g, dtype=torch.float64)
    new, new_grad = values_and_grads(lambda v: neighbour_std(v, idx), values, weight)
    old, old_grad = values_and_grads(lambda v: reference_std(v, idx), values, weight)
    assert (old == 0).any()
    torch.testing.assert_close(new, old, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(new_grad, old_grad, rtol=1e-10, atol=1e-12)


def test_neighbour_std_gradcheck():
    g = torch.Generator().manual_seed(1)
    values = torch.randn(12, 3, generator=g, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, 12, (9, 3), generator=g)
    idx[:, 0] = torch.arange(9)  # each row its own first neighbour, as the k-NN gives
    assert torch.autograd.gradcheck(lambda v: neighbour_std(v, idx), (values,))


def test_knn_std_terms_keep_the_neighbour_sets():
    """The query with workers finds the neighbours one thread finds, ties included."""
    g = torch.Generator().manual_seed(2)
    x = points_with_ties(3000, g).numpy()
    _, one = cKDTree(x).query(x, k=3)
    _, many = cKDTree(x).query(x, k=3, workers=2)
    np.testing.assert_array_equal(one, many)


@pytest.mark.parametrize("shape", [(5, 4, 6, 7), (2, 1, 3, 3), (3, 2, 2, 2)])
def test_total_variation_matches_autograd(shape):
    g = torch.Generator().manual_seed(3)
    volume = torch.randn(shape, generator=g, dtype=torch.float64)
    volume[:, :, :2] = volume[:, :, :1]  # equal neighbouring cells: zero differences
    new, new_grad = values_and_grads(sw.total_variation, volume, 0.7)
    old, old_grad = values_and_grads(reference_tv, volume, 0.7)
    torch.testing.assert_close(new, old, rtol=1e-12, atol=0, equal_nan=True)
    torch.testing.assert_close(new_grad, old_grad, rtol=1e-12, atol=1e-15)


def test_total_variation_of_a_zero_grid_has_zero_gradient():
    """The correction grid starts at zero: abs has no gradient there, and neither has the TV."""
    volume = torch.zeros(3, 4, 5, 6, requires_grad=True)
    sw.total_variation(volume).backward()
    assert torch.equal(volume.grad, torch.zeros_like(volume))


def test_total_variation_gradcheck():
    g = torch.Generator().manual_seed(4)
    volume = torch.randn(2, 3, 4, 5, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(sw.total_variation, (volume,))


@pytest.mark.parametrize("shape", [(24, 4, 6, 7), (4, 1, 3, 3), (1, 2, 2, 2)])
def test_magnitude_matches_autograd(shape):
    g = torch.Generator().manual_seed(6)
    volume = torch.randn(shape, generator=g, dtype=torch.float64)
    volume[:, :, :2] = 0.0  # zero cells, as the correction grid at initialisation
    new, new_grad = values_and_grads(sw.magnitude, volume, 0.3)
    old, old_grad = values_and_grads(reference_magnitude, volume, 0.3)
    torch.testing.assert_close(new, old, rtol=1e-12, atol=0)
    torch.testing.assert_close(new_grad, old_grad, rtol=1e-12, atol=1e-15)
    assert torch.equal(new_grad[:, :, :2], torch.zeros_like(new_grad[:, :, :2]))


def test_magnitude_gradcheck():
    g = torch.Generator().manual_seed(7)
    volume = torch.randn(3, 2, 4, 5, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(sw.magnitude, (volume,))


def test_results_do_not_depend_on_the_thread_count():
    """Sizes above PyTorch's parallel grain (32k elements), float32 as in training."""
    g = torch.Generator().manual_seed(5)
    x = torch.rand(6000, 3, generator=g)
    idx = torch.as_tensor(cKDTree(x.numpy()).query(x.numpy(), k=3)[1])
    values, volume = torch.randn(6000, 20, generator=g), torch.randn(8, 8, 32, 32, generator=g)
    before, results = torch.get_num_threads(), []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            std, std_grad = values_and_grads(lambda v: neighbour_std(v, idx), values, 0.3)
            tv, tv_grad = values_and_grads(sw.total_variation, volume, 0.3)
            mag, mag_grad = values_and_grads(sw.magnitude, volume, 0.3)
            results.append((std, std_grad, tv, tv_grad, mag, mag_grad))
    finally:
        torch.set_num_threads(before)
    assert all(torch.equal(a, b) for a, b in zip(*results))
