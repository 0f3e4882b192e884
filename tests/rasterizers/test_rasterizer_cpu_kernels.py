"""The cpu backend's projection kernels against the torch projection, and its worker threads."""

from __future__ import annotations

import threading

import pytest
import torch

from avatarkit.rasterizers import RasterInputs, RasterSettings
from avatarkit.rasterizers import cpu_backend as cb
from avatarkit.rasterizers.cpu_backend import CpuRasterizer, Project, Setup
from avatarkit.rasterizers.projection import campos_from_viewmats, project_gaussians
from avatarkit.rasterizers.sh import sh_to_rgb

from .scenes import edge_case_scene, random_scene


def setup_for(scene, dtype, antialiased=False, depth_channel=False, sh_degree=-1, near=0.01, far=1e10):
    return Setup(scene["width"], scene["height"], near, far, 0.3, antialiased, depth_channel, sh_degree, 16, 2,
                 cb.np.float64 if dtype == torch.float64 else cb.np.float32)  # fmt: skip


def kernel_projection(scene, inputs, antialiased=False, depth_channel=False, sh_degree=None):
    """(means2d, depths, conics, opacities, features, radii) from the numba projection."""
    use_sh = sh_degree is not None
    colors = inputs["colors"][None]
    campos = campos_from_viewmats(inputs["viewmats"]) if use_sh else None
    setup = setup_for(scene, inputs["means"].dtype, antialiased, depth_channel, sh_degree if use_sh else -1)
    out = Project.apply(setup, inputs["means"], inputs.get("quats"), inputs.get("scales"), inputs.get("covars"),
                        inputs["opacities"], colors, inputs["viewmats"], scene["Ks"], campos)  # fmt: skip
    return out[:6]


def torch_projection(scene, inputs, antialiased=False, depth_channel=False, sh_degree=None):
    """The same quantities from the readable torch projection and SH code, by autograd."""
    p = project_gaussians(inputs["means"], inputs.get("quats"), inputs.get("scales"), inputs.get("covars"),
                          inputs["opacities"], inputs["viewmats"], scene["Ks"], scene["width"], scene["height"],
                          antialiased=antialiased)  # fmt: skip
    C = inputs["viewmats"].shape[0]
    colors = inputs["colors"][None].expand(C, *inputs["colors"].shape)
    if sh_degree is not None:
        dirs = inputs["means"][None] - campos_from_viewmats(inputs["viewmats"])[:, None]
        colors = sh_to_rgb(sh_degree, dirs, colors)
    feats = torch.cat([colors, p.depths[..., None]], -1) if depth_channel else colors
    return p.means2d, p.depths, p.conics, p.opacities, feats, p.radii


def compare(scene, names, atol, rtol, dtype=torch.float32, **kwargs):
    """Values of every output, and gradients of a random weighted sum over visible pairs."""
    scene = dict(scene, Ks=scene["Ks"].to(dtype))
    base = {k: scene[k].to(dtype) for k in ("means", "quats", "scales", "opacities", "colors", "viewmats")}
    if "covars" in scene:
        base.update(covars=scene["covars"].to(dtype), quats=None, scales=None)
    results = []
    for fn in (kernel_projection, torch_projection):
        inputs = {k: None if v is None else v.detach().clone().requires_grad_(k in names) for k, v in base.items()}
        *outs, radii = fn(scene, inputs, **kwargs)
        results.append((outs, radii, inputs))
    (got, radii, got_in), (want, want_radii, want_in) = results
    assert torch.equal(radii, want_radii)
    seen = (radii > 0).any(-1)  # [C, N]
    assert seen.sum() > 0.5 * seen.numel(), "the scene must show most Gaussians"
    g = torch.Generator().manual_seed(0)
    losses = []
    for outs in (got, want):
        total = 0
        for o, ref in zip(outs, want):
            torch.testing.assert_close(o[seen].detach(), ref[seen].detach(), atol=atol, rtol=rtol)
            mask = seen.view(*seen.shape, *[1] * (o.dim() - 2))
            total = total + (o * torch.randn(o.shape, generator=g, dtype=dtype) * mask).sum()
        g.manual_seed(0)
        losses.append(total)
    for loss, inputs in zip(losses, (got_in, want_in)):
        loss.backward()
    for k in names:
        ref = want_in[k].grad
        err = (got_in[k].grad - ref).abs().max() / ref.abs().max().clamp_min(1e-12)
        assert err < rtol * 10, f"{k}: max gradient error {err:.2e} of the largest"


def scene_for_projection(seed=0, n=300):
    scene = random_scene(n=n, width=64, height=48, n_cams=3, seed=seed, dtype=torch.float64, scale=(0.01, 0.2))
    return scene


@pytest.mark.parametrize("antialiased", [False, True])
def test_projection_matches_torch_in_float64(antialiased):
    names = ["means", "quats", "scales", "opacities", "colors", "viewmats"]
    compare(scene_for_projection(), names, atol=1e-9, rtol=1e-9, dtype=torch.float64, antialiased=antialiased,
            depth_channel=True)  # fmt: skip


def test_projection_matches_torch_in_float32():
    names = ["means", "quats", "scales", "opacities", "colors", "viewmats"]
    compare(scene_for_projection(seed=1), names, atol=1e-4, rtol=2e-5, antialiased=True, depth_channel=True)


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
def test_projection_spherical_harmonics_match_torch(sh_degree):
    scene = scene_for_projection(seed=2)
    g = torch.Generator().manual_seed(sh_degree)
    scene["colors"] = 0.4 * torch.randn(300, 16, 3, generator=g, dtype=torch.float64)
    compare(scene, ["means", "colors", "viewmats"], atol=1e-9, rtol=1e-9, dtype=torch.float64, sh_degree=sh_degree)


def test_projection_covariances_match_torch():
    scene = scene_for_projection(seed=3)
    a = torch.randn(300, 3, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.08
    scene["covars"] = a @ a.transpose(1, 2) + a * 0.01  # not symmetric: the kernel must not assume it
    compare(scene, ["means", "covars", "opacities", "viewmats"], atol=1e-9, rtol=1e-9, dtype=torch.float64,
            antialiased=True)  # fmt: skip


def test_projection_culls_like_torch():
    """Behind the camera, across the near plane, off-screen, degenerate, huge: same boxes as torch."""
    scene = edge_case_scene(dtype=torch.float64)
    for near, far in ((0.01, 1e10), (2.6, 3.4)):
        inputs = {k: scene[k] for k in ("means", "quats", "scales", "opacities", "colors", "viewmats")}
        setup = setup_for(scene, torch.float64, near=near, far=far)
        radii = Project.apply(setup, inputs["means"], inputs["quats"], inputs["scales"], None, inputs["opacities"],
                              inputs["colors"][None], inputs["viewmats"], scene["Ks"], None)[5]  # fmt: skip
        want = project_gaussians(inputs["means"], inputs["quats"], inputs["scales"], None, inputs["opacities"],
                                 inputs["viewmats"], scene["Ks"], scene["width"], scene["height"], near, far).radii  # fmt: skip
        assert torch.equal(radii, want)


@pytest.mark.gradcheck
@pytest.mark.parametrize("variant", ["quats", "covars", "sh"])
def test_gradcheck_projection_kernel_exhaustively(variant):
    """Every input element of the hand-written projection backward, one at a time (no fast mode)."""
    scene = random_scene(n=5, width=16, height=14, n_cams=2, seed=6, dtype=torch.float64, extent=0.5, scale=(0.08, 0.3))
    names = ["means", "opacities", "viewmats", "colors"] + (["covars"] if variant == "covars" else ["quats", "scales"])
    if variant == "covars":
        a = torch.randn(5, 3, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.15
        scene["covars"] = a @ a.transpose(1, 2) + 1e-3 * torch.eye(3, dtype=torch.float64)
    sh_degree = 3 if variant == "sh" else None
    if variant == "sh":
        scene["colors"] = 0.3 * torch.randn(5, 16, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    inputs = [scene[k].detach().clone().requires_grad_(True) for k in names]

    def outputs(*tensors):
        given = dict(zip(names, tensors))
        return tuple(kernel_projection(scene, given, antialiased=True, depth_channel=True, sh_degree=sh_degree)[:5])

    radii = kernel_projection(scene, dict(zip(names, inputs)), antialiased=True, sh_degree=sh_degree)[5]
    assert (radii > 0).all(), "culled pairs get no gradient: keep every pair visible"
    assert torch.autograd.gradcheck(outputs, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def render_with(threads, scene):
    raster = CpuRasterizer(CpuRasterizer.Config(threads=threads))
    leaves = {k: scene[k].detach().clone().requires_grad_(True) for k in ("means", "quats", "scales", "opacities")}
    colors, alphas, meta = raster(RasterInputs(**dict(scene, **leaves)), RasterSettings(render_mode="RGB+D")).as_gsplat()
    (colors.square().sum() + alphas.sum()).backward()
    return colors.detach(), {k: v.grad for k, v in leaves.items()}


def test_results_do_not_depend_on_the_number_of_threads():
    scene = random_scene(n=3000, width=96, height=80, n_cams=2, seed=7, scale=(0.01, 0.06))
    one = render_with(1, scene)
    for threads in (2, 3):
        many = render_with(threads, scene)
        assert torch.equal(one[0], many[0])
        for k in one[1]:
            assert torch.equal(one[1][k], many[1][k]), k


def test_concurrent_renders_from_two_threads():
    """Two Python threads share the worker pool; each gets exactly its own serial result."""
    scenes = [random_scene(n=3000, width=96, height=80, n_cams=1, seed=s, scale=(0.01, 0.06)) for s in (8, 9)]
    want = [render_with(2, s) for s in scenes]
    got: list = [None, None]
    errors: list = []

    def work(i):
        try:
            for _ in range(3):
                got[i] = render_with(2, scenes[i])
        except Exception as e:  # surfaced below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for (img, grads), (img_ref, grads_ref) in zip(got, want):
        assert torch.equal(img, img_ref)
        for k in grads:
            assert torch.equal(grads[k], grads_ref[k])
