"""Parity of the gsplat backend with the torch reference on the same CUDA device.

Skipped without CUDA or without gsplat. Scenes keep opacities ≤ 0.95, below both alpha
clamps (gsplat 0.999, 3DGS 0.99), so the two implementations follow the same rules.
"""

from __future__ import annotations

import pytest
import torch

from avatarkit.errors import AvatarkitError
from avatarkit.rasterizers import rasterize
from avatarkit.rasterizers.gsplat_backend import load_gsplat

from .scenes import edge_case_scene, random_scene


def _available() -> bool:
    try:
        load_gsplat()
    except AvatarkitError:
        return False
    return True


pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not _available(), reason="needs CUDA and gsplat")]


def visible(radii):
    """Pairs with a screen box: gsplat 1.5 gives radii [C, N, 2], 1.4 gave [C, N]."""
    return (radii > 0).all(-1) if radii.dim() == 3 else radii > 0


def on_cuda(scene):
    return {k: (v.cuda() if torch.is_tensor(v) else v) for k, v in scene.items()}


@pytest.mark.parametrize("render_mode", ["RGB", "D", "ED", "RGB+D", "RGB+ED"])
@pytest.mark.parametrize("rasterize_mode", ["classic", "antialiased"])
def test_images_match_torch(render_mode, rasterize_mode):
    scene = on_cuda(random_scene(seed=1))
    bg = torch.tensor([[0.2, 0.5, 0.9], [1.0, 0.0, 0.3]], device="cuda")
    kw = dict(backgrounds=bg, render_mode=render_mode, rasterize_mode=rasterize_mode)
    got_c, got_a, meta = rasterize(**scene, **kw, backend="gsplat")
    want_c, want_a, ref = rasterize(**scene, **kw, backend="torch")
    torch.testing.assert_close(got_a, want_a, atol=1e-4, rtol=0)
    torch.testing.assert_close(got_c, want_c, atol=1e-4, rtol=1e-4)
    seen = (ref["radii"] > 0).all(-1)  # gsplat leaves culled entries unwritten
    assert torch.equal(visible(meta["radii"]), seen)
    torch.testing.assert_close(meta["means2d"][seen], ref["means2d"][seen], atol=1e-3, rtol=1e-5)
    torch.testing.assert_close(meta["depths"][seen], ref["depths"][seen])


@pytest.mark.parametrize("sh_degree", [None, 0, 3])
def test_edge_cases_sh_and_covariances_match_torch(sh_degree):
    scene = on_cuda(edge_case_scene())
    if sh_degree is not None:
        scene["colors"] = 0.3 * torch.randn(36, 16, 3, generator=torch.Generator().manual_seed(0)).cuda()
    got = rasterize(**scene, sh_degree=sh_degree, backend="gsplat")
    want = rasterize(**scene, sh_degree=sh_degree, backend="torch")
    torch.testing.assert_close(got[0], want[0], atol=1e-4, rtol=1e-4)
    a = torch.randn(36, 3, 3, generator=torch.Generator().manual_seed(1)).cuda() * 0.1
    scene.update(covars=a @ a.transpose(1, 2) + 1e-4 * torch.eye(3, device="cuda"), quats=None, scales=None)
    got = rasterize(**scene, sh_degree=sh_degree, backend="gsplat")
    want = rasterize(**scene, sh_degree=sh_degree, backend="torch")
    torch.testing.assert_close(got[0], want[0], atol=1e-4, rtol=1e-4)


def grads(backend, scene):
    leaves = {k: scene[k].detach().clone().requires_grad_(True)
              for k in ("means", "quats", "scales", "opacities", "colors", "backgrounds")}  # fmt: skip
    colors, alphas, meta = rasterize(**dict(scene, **leaves), render_mode="RGB+D", backend=backend)
    meta["means2d"].retain_grad()
    g = torch.Generator(device="cuda").manual_seed(0)
    w_c = torch.rand(colors.shape, generator=g, device="cuda")
    w_a = torch.rand(alphas.shape, generator=g, device="cuda")
    ((colors * w_c).sum() + (alphas * w_a).sum()).backward()
    out = {k: v.grad for k, v in leaves.items()}
    out["means2d"] = meta["means2d"].grad
    return out


def test_gradients_match_torch():
    scene = on_cuda(random_scene(n=2000, width=64, height=64, n_cams=1, seed=11, scale=(0.01, 0.08)))
    scene["backgrounds"] = torch.tensor([[0.2, 0.4, 0.6]], device="cuda")
    got, want = grads("gsplat", scene), grads("torch", scene)
    for key in want:
        err = (got[key] - want[key]).abs().max() / want[key].abs().max().clamp_min(1e-12)
        assert err < 1e-3, f"{key}: max error {err:.2e} of the largest gradient"
