"""Gradients: float64 gradchecks at tiny sizes, and cpu against torch at a realistic size."""

from __future__ import annotations

import pytest
import torch

from avatarkit.rasterizers import rasterize

from .scenes import random_scene

BACKENDS = ["torch", "cpu"]


def tiny_scene(seed=0, n=6):
    scene = random_scene(n=n, width=16, height=14, n_cams=2, seed=seed, dtype=torch.float64, extent=0.5,
                         scale=(0.08, 0.3))  # fmt: skip
    scene["opacities"] = 0.1 + 0.8 * torch.rand(n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return scene


def check_gradients(backend, scene, names, **kwargs):
    """gradcheck of a random projection of every output w.r.t. the tensors ``names`` of ``scene``."""
    g = torch.Generator().manual_seed(1)
    inputs = [scene[k].detach().clone().requires_grad_(True) for k in names]

    def render(*tensors):
        args = dict(scene, **dict(zip(names, tensors)))
        colors, alphas, _ = rasterize(**args, **kwargs, backend=backend)
        return colors, alphas

    colors, alphas = render(*inputs)
    weights = [torch.randn(colors.shape, generator=g, dtype=torch.float64),
               torch.randn(alphas.shape, generator=g, dtype=torch.float64)]  # fmt: skip

    def loss(*tensors):
        c, a = render(*tensors)
        return (c * weights[0]).sum() + (a * weights[1]).sum()

    # fast_mode checks random directional derivatives: as strict per direction, far fewer evaluations.
    assert torch.autograd.gradcheck(loss, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


@pytest.mark.gradcheck
@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_every_input(backend):
    scene = tiny_scene()
    scene["backgrounds"] = torch.tensor([[0.3, 0.6, 0.1], [0.9, 0.2, 0.5]], dtype=torch.float64)
    names = ["means", "quats", "scales", "opacities", "colors", "backgrounds", "viewmats"]
    check_gradients(backend, scene, names, render_mode="RGB+D")


@pytest.mark.gradcheck
@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_antialiased_expected_depth(backend):
    check_gradients(backend, tiny_scene(seed=2), ["means", "scales", "opacities"], render_mode="ED",
                    rasterize_mode="antialiased")  # fmt: skip


@pytest.mark.gradcheck
@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_covariances(backend):
    scene = tiny_scene(seed=3)
    a = torch.randn(6, 3, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.15
    scene["covars"] = a @ a.transpose(1, 2) + 1e-3 * torch.eye(3, dtype=torch.float64)
    scene["quats"] = scene["scales"] = None
    check_gradients(backend, scene, ["covars", "means"])


@pytest.mark.gradcheck
@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_spherical_harmonics(backend):
    scene = tiny_scene(seed=4)
    scene["colors"] = 0.3 * torch.randn(6, 16, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    check_gradients(backend, scene, ["colors", "means", "viewmats"], sh_degree=3)


def realistic_grads(backend, scene):
    """Gradients of a fixed random loss for every input, the means2d gradient included."""
    inputs = {k: scene[k].detach().clone().requires_grad_(True) for k in ("means", "quats", "scales", "opacities",
                                                                         "colors", "backgrounds")}  # fmt: skip
    colors, alphas, meta = rasterize(**dict(scene, **inputs), render_mode="RGB+ED", backend=backend)
    meta["means2d"].retain_grad()
    g = torch.Generator().manual_seed(0)
    loss = (colors * torch.rand(colors.shape, generator=g)).sum() + (alphas * torch.rand(alphas.shape, generator=g)).sum()
    loss.backward()
    out = {k: v.grad for k, v in inputs.items()}
    out["means2d"] = meta["means2d"].grad
    return colors, out


def test_cpu_gradients_match_torch_at_realistic_size():
    scene = random_scene(n=2000, width=64, height=64, n_cams=1, seed=11, scale=(0.01, 0.08))
    scene["backgrounds"] = torch.tensor([[0.2, 0.4, 0.6]])
    img_torch, ref = realistic_grads("torch", scene)
    img_cpu, got = realistic_grads("cpu", scene)
    torch.testing.assert_close(img_cpu, img_torch, atol=2e-5, rtol=1e-4)
    for key, want in ref.items():
        scale = want.abs().max().clamp_min(1e-12)
        err = (got[key] - want).abs().max() / scale
        assert err < 1e-4, f"{key}: max error {err:.2e} of the largest gradient"


@pytest.mark.gradcheck
def test_gradcheck_cpu_pixel_stage_exhaustively():
    """Every input element of the hand-written numba backward, one at a time (no fast mode)."""
    from avatarkit.rasterizers.cpu_backend import PixelStage, bin_tiles
    from avatarkit.rasterizers.projection import project_gaussians

    s = tiny_scene(seed=5, n=8)
    proj = project_gaussians(s["means"], s["quats"], s["scales"], None, s["opacities"], s["viewmats"], s["Ks"], 16, 14)
    plan, _ = bin_tiles(proj, 16, 14, 16)
    colors = torch.rand(2, 8, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    bg = torch.tensor([[0.1, 0.7, 0.4, 0.0], [0.5, 0.5, 0.2, 0.0]], dtype=torch.float64)
    inputs = [t.detach().clone().requires_grad_(True) for t in (proj.means2d, proj.conics, colors, proj.opacities, bg)]
    assert torch.autograd.gradcheck(lambda *t: PixelStage.apply(*t, plan), inputs, eps=1e-6, atol=1e-6, rtol=1e-4)
