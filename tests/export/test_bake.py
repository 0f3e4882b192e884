"""Baking: covariances to quaternion + scale, SH in per-Gaussian frames to world SH."""

import math

import numpy as np
import pytest
import torch

from avatarkit.export.bake import bake, world_sh
from avatarkit.gaussians import QuatScaleGaussians, covariance_to_quat_scale
from avatarkit.rasterizers.sh import sh_to_rgb
from avatarkit.rotations import axis_angle_to_rotmat, quat_to_rotmat


def random_rotations(n: int, g: torch.Generator) -> torch.Tensor:
    return axis_angle_to_rotmat(torch.randn(n, 3, generator=g, dtype=torch.float64) * 2)


def test_covariances_become_a_proper_rotation_and_scales():
    g = torch.Generator().manual_seed(0)
    # A non-orthonormal blend (as LBS makes) pushed into Σ = A·S²·Aᵀ.
    A = random_rotations(64, g) + 0.3 * torch.randn(64, 3, 3, generator=g, dtype=torch.float64)
    S = torch.rand(64, 3, generator=g, dtype=torch.float64) + 0.05
    cov = A @ torch.diag_embed(S**2) @ A.transpose(1, 2)
    quats, scales = covariance_to_quat_scale(cov)
    R = quat_to_rotmat(quats)
    np.testing.assert_allclose(torch.linalg.det(R).numpy(), 1.0, atol=1e-10)
    rebuilt = R @ torch.diag_embed(scales**2) @ R.transpose(1, 2)
    np.testing.assert_allclose(rebuilt.numpy(), cov.numpy(), rtol=1e-9, atol=1e-12)
    # The determinant (product of variances) is what the blend made.
    np.testing.assert_allclose(scales.prod(1).numpy() ** 2, torch.linalg.det(cov).numpy(), rtol=1e-8)


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_orthonormal_frames_rotate_exactly(degree):
    g = torch.Generator().manual_seed(degree)
    n, k = 40, (degree + 1) ** 2
    frames = random_rotations(n, g)
    frames[::3, :, 0] *= -1  # reflections too: every band is closed under O(3)
    sh = torch.randn(n, k, 3, generator=g, dtype=torch.float64)
    world, residual, deviation = world_sh(sh, frames, degree)
    assert deviation < 1e-12 and residual < 1e-10
    dirs = torch.randn(n, 50, 3, generator=g, dtype=torch.float64)  # fresh directions, not the fitting ones
    local = torch.einsum("nij,nsi->nsj", frames, dirs)  # frameᵀ·d
    want = sh_to_rgb(degree, local, sh[:, None].expand(n, 50, k, 3))
    got = sh_to_rgb(degree, dirs, world[:, None].expand(n, 50, k, 3))
    np.testing.assert_allclose(got.numpy(), want.numpy(), atol=1e-10)


def test_degree_one_matches_the_closed_form():
    """Degree 1 is linear in the direction, basis C₁·(−y, z, −x): with v = (−c₃, −c₁, c₂), v' = F·v."""
    g = torch.Generator().manual_seed(7)
    frames = random_rotations(16, g)
    sh = torch.randn(16, 4, 3, generator=g, dtype=torch.float64)
    world, _, _ = world_sh(sh, frames, 1)
    v = torch.stack([-sh[:, 3], -sh[:, 1], sh[:, 2]], 1)  # [N, 3 (x, y, z), 3 (rgb)]
    v_world = frames @ v
    expected = torch.stack([sh[:, 0], -v_world[:, 1], v_world[:, 2], -v_world[:, 0]], 1)
    np.testing.assert_allclose(world.numpy(), expected.numpy(), atol=1e-12)


def test_non_orthonormal_frames_are_fitted_and_reported():
    g = torch.Generator().manual_seed(3)
    n = 30
    R0 = random_rotations(n, g)
    w = torch.rand(n, 1, 1, generator=g, dtype=torch.float64)
    frames = w * R0 + (1 - w) * (R0 @ axis_angle_to_rotmat(torch.full((n, 3), 0.2, dtype=torch.float64)))
    sh = torch.randn(n, 4, 3, generator=g, dtype=torch.float64) * 0.3
    gs = QuatScaleGaussians(means=torch.zeros(n, 3), opacities=torch.full((n,), 0.5),
                   quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1), scales=torch.ones(n, 3), sh=sh.float(),
                   sh_frames=frames.float())  # fmt: skip
    baked = bake(gs, 1)
    assert len(baked.notes) == 1 and "not orthonormal" in baked.notes[0]
    # The world fit stays close to the true colour at fresh directions: closer than DC alone.
    dirs = torch.randn(n, 64, 3, generator=g, dtype=torch.float64)
    local = torch.einsum("nij,nsi->nsj", frames, dirs)
    want = sh_to_rgb(1, local, sh[:, None].expand(n, 64, 4, 3))
    got = sh_to_rgb(1, dirs, baked.gaussians.sh.double()[:, None].expand(n, 64, 4, 3))
    dc_only = sh_to_rgb(0, dirs, sh[:, None].expand(n, 64, 4, 3))
    assert (got - want).abs().max() < 0.2 * (dc_only - want).abs().max()
