"""The torch and cpu backends against the brute-force dense renderer."""

from __future__ import annotations

import pytest
import torch

from avatarkit.errors import AvatarkitError
from avatarkit.rasterizers import rasterize

from .dense_reference import render_dense
from .scenes import edge_case_scene, empty_scene, random_scene

BACKENDS = ["torch", "cpu"]
MODES = ["RGB", "D", "ED", "RGB+D", "RGB+ED"]


def check_against_dense(backend, scene, atol=1e-5, **kwargs):
    """Renders ``scene`` with ``backend`` and the dense reference; images and alphas must agree."""
    colors, alphas, meta = rasterize(**scene, **kwargs, backend=backend)
    ref_colors, ref_alphas = render_dense(**scene, **{k: v for k, v in kwargs.items() if k != "tile_size"})
    C, H, W = scene["viewmats"].shape[0], scene["height"], scene["width"]
    assert colors.shape == ref_colors.shape and alphas.shape == (C, H, W, 1)
    torch.testing.assert_close(alphas.double(), ref_alphas, atol=atol, rtol=0)
    if kwargs.get("render_mode", "RGB") in ("ED", "RGB+ED"):
        # Expected depth divides by alpha: compare it relatively, and the accumulated depth tightly.
        torch.testing.assert_close(colors[..., -1:].double(), ref_colors[..., -1:], atol=atol, rtol=1e-4)
        torch.testing.assert_close((colors[..., -1:] * alphas).double(), ref_colors[..., -1:] * ref_alphas,
                                   atol=atol, rtol=0)  # fmt: skip
        colors, ref_colors = colors[..., :-1], ref_colors[..., :-1]
    torch.testing.assert_close(colors.double(), ref_colors, atol=atol, rtol=0)
    return colors, alphas, meta


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("render_mode", MODES)
@pytest.mark.parametrize("rasterize_mode", ["classic", "antialiased"])
def test_modes_match_dense(backend, render_mode, rasterize_mode):
    scene = random_scene(seed=1)
    bg = torch.tensor([[0.2, 0.5, 0.9], [1.0, 0.0, 0.3]])
    check_against_dense(backend, scene, backgrounds=bg, render_mode=render_mode, rasterize_mode=rasterize_mode)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("rasterize_mode", ["classic", "antialiased"])
def test_edge_cases_match_dense(backend, rasterize_mode):
    scene = edge_case_scene()
    _, _, meta = check_against_dense(backend, scene, rasterize_mode=rasterize_mode, render_mode="RGB+D")
    radii = meta["radii"]
    assert radii.dtype == torch.int32 and radii.shape == (2, 36, 2)
    assert (radii[0, 0:3] == 0).all(), "Gaussians behind the camera are culled"
    assert (radii[:, 6:9] == 0).all(), "off-screen Gaussians are culled"
    assert (radii[0, 12:14] > 0).all() and (meta["tiles_per_gauss"][0, 12:14] == 6).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_near_and_far_planes(backend):
    scene = random_scene(seed=4)
    check_against_dense(backend, scene, near_plane=2.6, far_plane=3.4)


@pytest.mark.parametrize("backend", BACKENDS)
def test_dense_scene_terminates_early(backend):
    """Hundreds of nearly opaque layers: pixels stop at T < 1e-4 long before the last one."""
    scene = random_scene(n=300, width=24, height=20, n_cams=1, seed=5, scale=(0.2, 0.6))
    scene["opacities"] = torch.full_like(scene["opacities"], 0.98)
    check_against_dense(backend, scene)


@pytest.mark.parametrize("backend", BACKENDS)
def test_opaque_gaussians_are_clamped_at_alpha_0_99(backend):
    """Opacity 1 at a Gaussian's centre: 3DGS composites at most alpha 0.99 a layer."""
    scene = random_scene(n=40, width=24, height=20, n_cams=1, seed=6, scale=(0.2, 0.6))
    scene["opacities"] = torch.ones_like(scene["opacities"])
    check_against_dense(backend, scene)


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_scene_is_background(backend):
    scene = empty_scene()
    bg = torch.tensor([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    colors, alphas, meta = rasterize(**scene, backgrounds=bg, backend=backend)
    assert colors.shape == (2, 30, 40, 3) and (alphas == 0).all()
    torch.testing.assert_close(colors, bg[:, None, None, :].expand_as(colors))
    assert meta["flatten_ids"].numel() == 0 and meta["means2d"].shape == (2, 0, 2)


@pytest.mark.parametrize("backend", BACKENDS)
def test_precomputed_covariances(backend):
    scene = random_scene(seed=6)
    a = torch.randn(40, 3, 3, generator=torch.Generator().manual_seed(0)) * 0.1
    scene["covars"] = a @ a.transpose(1, 2) + 1e-4 * torch.eye(3)  # not from any rotation and scale
    scene["quats"] = scene["scales"] = None
    check_against_dense(backend, scene, rasterize_mode="antialiased")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
def test_spherical_harmonics(backend, sh_degree):
    scene = random_scene(seed=7 + sh_degree)
    coeffs = torch.randn(40, 16, 3, generator=torch.Generator().manual_seed(sh_degree)) * 0.3
    scene["colors"] = coeffs
    check_against_dense(backend, scene, sh_degree=sh_degree)
    scene["colors"] = coeffs[None].repeat(2, 1, 1, 1) * torch.tensor([1.0, 0.5])[:, None, None, None]
    check_against_dense(backend, scene, sh_degree=sh_degree)


@pytest.mark.parametrize("backend", BACKENDS)
def test_per_camera_colors_and_many_channels(backend):
    scene = random_scene(n_cams=3, seed=8)
    scene["colors"] = torch.rand(3, 40, 5, generator=torch.Generator().manual_seed(1))
    check_against_dense(backend, scene, backgrounds=torch.rand(3, 5, generator=torch.Generator().manual_seed(2)))


@pytest.mark.parametrize("backend", BACKENDS)
def test_float64_matches_dense_exactly(backend):
    """In float64 only rounding separates the backends from the reference."""
    scene = edge_case_scene(dtype=torch.float64)
    check_against_dense(backend, scene, atol=1e-10, render_mode="RGB+D", rasterize_mode="antialiased")


@pytest.mark.parametrize("backend", BACKENDS)
def test_meta_layout(backend):
    scene = random_scene(seed=9)
    scene["means"].requires_grad_(True)
    colors, _, meta = rasterize(**scene, backend=backend)
    C, N = 2, 40
    assert meta["means2d"].shape == (C, N, 2) and not meta["means2d"].is_leaf
    assert meta["conics"].shape == (C, N, 3) and meta["depths"].shape == (C, N)
    assert meta["opacities"].shape == (C, N)
    assert (meta["width"], meta["height"], meta["n_cameras"], meta["tile_size"]) == (40, 30, 2, 16)
    assert (meta["tile_width"], meta["tile_height"]) == (3, 2)
    assert meta["isect_offsets"].shape == (C, 2, 3)
    assert int(meta["tiles_per_gauss"].sum()) == meta["flatten_ids"].numel() == meta["isect_ids"].numel()
    assert (meta["isect_ids"][1:] >= meta["isect_ids"][:-1]).all(), "sorted by tile, then depth"
    meta["means2d"].retain_grad()
    colors.sum().backward()
    assert meta["means2d"].grad is not None and meta["means2d"].grad.abs().sum() > 0


def test_backends_bin_identically():
    scene = random_scene(seed=10)
    _, _, a = rasterize(**scene, backend="torch")
    _, _, b = rasterize(**scene, backend="cpu")
    for key in ("tiles_per_gauss", "flatten_ids", "isect_offsets"):
        assert torch.equal(a[key], b[key]), key
    # Keys are (tile << 32) | float32 depth bits. The cpu projection rounds a float64 depth
    # once where torch rounds every float32 step, so the depths may differ in the last bits.
    assert torch.equal(a["isect_ids"] >> 32, b["isect_ids"] >> 32)
    depth = lambda ids: (ids & 0xFFFFFFFF).to(torch.int32).view(torch.float32)  # noqa: E731
    torch.testing.assert_close(depth(b["isect_ids"]), depth(a["isect_ids"]), rtol=1e-6, atol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_other_tile_sizes(backend):
    check_against_dense(backend, random_scene(seed=12), tile_size=8)
    check_against_dense(backend, random_scene(seed=13), tile_size=5)


def test_cpu_rejects_tiles_larger_than_its_kernels():
    with pytest.raises(AvatarkitError, match="tile_size"):
        rasterize(**random_scene(), tile_size=32, backend="cpu")


@pytest.mark.parametrize("backend", BACKENDS)
def test_covariances_from_quats_and_scales_render_the_same(backend):
    from avatarkit.rasterizers.projection import covariance_from_quat_scale

    scene = random_scene(seed=14)
    want = rasterize(**scene, backend=backend)
    covars = covariance_from_quat_scale(scene["quats"], scene["scales"])
    got = rasterize(**dict(scene, quats=None, scales=None, covars=covars), backend=backend)
    torch.testing.assert_close(got[0], want[0], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(got[2]["conics"], want[2]["conics"], atol=1e-4, rtol=1e-4)
