"""The deformers' regularisers, targets, grids and networks against the official formulas.

Each reference below is written out in this file, in float64 and in the official code's own
tensor layout, from: GART ``lib_gart/voxel_deformer.py`` (grid, diffusion, TV, magnitude),
``lib_gart/model.py::compute_reg`` and ``solver.py::compute_reg3D`` (k-NN std terms),
``lib_gart/model_utils.py`` (Da-pose), ``profiles/people/people_2m.yaml`` (weights); HUGS
``hugs/models/hugs_wo_trimlp.py::smpl_lbsweight_top_k`` (weight target),
``hugs/models/modules/decoders.py`` (deformation head), ``hugs_trimlp.py`` (init, star
pose); GauHuman ``nets/mlp_delta_weight_lbs.py`` (offset MLP), ``scene/dataset_readers.py``
(big pose, initial colour); GaussianAvatars ``scene/gaussian_model.py`` (initial colour).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree
from torch.nn import functional as F

from avatarkit.body_models import build as build_body
from avatarkit.body_models.files import write_smpl
from avatarkit.deformers import DEFORMERS
from avatarkit.deformers import skinning_weights as sw
from avatarkit.deformers.lbs import canonical_body_pose, subdivide_to_count
from avatarkit.gaussians import GaussianSet
from builders import compose_group

SH_C0 = 0.28209479177387814
#: people_2m.yaml's regulariser weights (zju_3m.yaml: K 6 and 0.01 for the five std terms).
PEOPLE_2M = {"CANONICAL_SPACE_REG_K": 3, "LAMBDA_STD_Q": 0.001, "LAMBDA_STD_S": 0.001, "LAMBDA_STD_O": 0.001,
             "LAMBDA_STD_CD": 0.001, "LAMBDA_STD_CH": 0.001, "LAMBDA_STD_W": 0.3, "LAMBDA_STD_W_REST": 0.5,
             "LAMBDA_W_NORM": 0.3, "LAMBDA_W_REST_NORM": 0.3, "LAMBDA_SMALL_SCALE": 0.05}  # fmt: skip


@pytest.fixture(scope="module")
def body(tmp_path_factory):
    path = write_smpl(tmp_path_factory.mktemp("smpl") / "SMPL_NEUTRAL.npz", fmt="npz")
    return build_body("smpl", model_path=str(path))


def preset(name: str, *small: str) -> dict:
    """A composed deformer preset (``deformer=<name>``) as a dict, sizes shrunk by ``small``
    (overrides below ``deformer``, ``weights.resolution=16``)."""
    return compose_group("deformer", name, [f"deformer.{s}" for s in small])


def voxel(verts, W, **cfg) -> sw.VoxelWeights:
    """GART's voxel source over a body's vertices [V, 3] and weights [V, J]."""
    return sw.VoxelWeights(sw.VoxelWeights.Config(**cfg), verts, W)


def prepared(body, cfg: dict):
    deformer = DEFORMERS.build(cfg, body=body)
    deformer.prepare({"betas": torch.zeros(1, 10)})
    return deformer


# -- GART ------------------------------------------------------------------------------------


def gart_tv(d):
    """voxel_deformer.get_tv on a [1, C, D, H, W] volume."""
    tv_x = torch.abs(d[:, :, 1:, :, :] - d[:, :, :-1, :, :]).mean()
    tv_y = torch.abs(d[:, :, :, 1:, :] - d[:, :, :, :-1, :]).mean()
    tv_z = torch.abs(d[:, :, :, :, 1:] - d[:, :, :, :, :-1]).mean()
    return (tv_x + tv_y + tv_z) / 3.0


def gart_mag(d):
    """voxel_deformer.get_mag on a [1, C, D, H, W] volume."""
    return torch.norm(d, dim=1).mean()


def gart_diffuse(weights, passes):
    """The smoothing loop of voxel_deformer._query_weights_smpl on [1, C, d, h, w]."""
    weights = weights.clone()
    for _ in range(passes):
        mean = (weights[:, :, 2:, 1:-1, 1:-1] + weights[:, :, :-2, 1:-1, 1:-1] + weights[:, :, 1:-1, 2:, 1:-1]
                + weights[:, :, 1:-1, :-2, 1:-1] + weights[:, :, 1:-1, 1:-1, 2:] + weights[:, :, 1:-1, 1:-1, :-2]) / 6.0
        weights[:, :, 1:-1, 1:-1, 1:-1] = (weights[:, :, 1:-1, 1:-1, 1:-1] - mean) * 0.7 + mean
        weights = weights / weights.sum(1, keepdim=True)
    return weights


def gart_nodes(vtx, d, h, w):
    """VoxelDeformer.__init__'s grid_denorm for a human (short axis d = z, long axis h). [d·h·w, 3]"""
    ratio = h / d
    x = torch.linspace(-1, 1, w, dtype=torch.float64).view(1, 1, 1, w).expand(1, d, h, w)
    y = torch.linspace(-1, 1, h, dtype=torch.float64).view(1, 1, h, 1).expand(1, d, h, w)
    z = torch.linspace(-1, 1, d, dtype=torch.float64).view(1, d, 1, 1).expand(1, d, h, w)
    grid = torch.cat((x, y, z), dim=0).reshape(3, -1).T.clone()
    lo, hi = vtx.min(0).values, vtx.max(0).values
    offset = (lo + hi) * 0.5
    scale = (hi - lo).max() / 2 * 1.2
    grid[:, 2] /= ratio
    return grid * scale + offset


def gart_idw(nodes, verts, weights, k):
    """_query_weights_smpl's inverse-distance step, with brute-force neighbours. [M, J]"""
    dist, idx = torch.cdist(nodes, verts).topk(k, largest=False)
    dist = dist.clamp(0.0001, 1.0)
    ws = 1.0 / dist
    ws = ws / ws.sum(-1, keepdim=True)
    return (ws[..., None] * weights[idx]).sum(-2)


def gart_knn_std(xyz, rotation, s, o, f_dc, f_rest, K):
    """model.compute_reg's five std terms (q, s, o, colour, SH), k-NN by brute force (self included)."""
    nn_ind = torch.cdist(xyz, xyz).topk(K, largest=False).indices
    q_std = rotation[nn_ind, :].std(dim=1).mean()
    s_std = s[nn_ind, :].std(dim=1).mean()
    o_std = o[nn_ind, :].std(dim=1).mean()
    cd_std = f_dc[nn_ind, :].std(dim=1).mean()
    ch_std = f_rest[nn_ind, :].std(dim=1).mean()
    return q_std, s_std, o_std, cd_std, ch_std


def test_total_variation_and_magnitude_are_garts():
    g = torch.Generator().manual_seed(0)
    volume = torch.randn(5, 4, 6, 7, generator=g, dtype=torch.float64)
    torch.testing.assert_close(sw.total_variation(volume), gart_tv(volume[None]), rtol=1e-12, atol=0)
    torch.testing.assert_close(sw.magnitude(volume), gart_mag(volume[None]), rtol=1e-12, atol=0)


def test_gart_preset_weights_are_the_profiles():
    cfg = preset("gart")
    w = cfg["weights"]
    assert (w["tv"], w["latent_tv"]) == (PEOPLE_2M["LAMBDA_STD_W"], PEOPLE_2M["LAMBDA_STD_W_REST"])
    assert (w["magnitude"], w["latent_magnitude"]) == (PEOPLE_2M["LAMBDA_W_NORM"], PEOPLE_2M["LAMBDA_W_REST_NORM"])
    assert [cfg[f"knn_std_{a}"] for a in ("q", "s", "o", "color", "sh")] == [
        PEOPLE_2M[f"LAMBDA_STD_{a}"] for a in ("Q", "S", "O", "CD", "CH")]  # fmt: skip
    assert cfg["knn_std_k"] == PEOPLE_2M["CANONICAL_SPACE_REG_K"] and cfg["small_scale"] == PEOPLE_2M["LAMBDA_SMALL_SCALE"]


def test_gart_regularisers_are_the_official_terms(body):
    deformer = prepared(body, preset("gart", "weights.resolution=16", "weights.smoothing=2"))
    params, attrs = deformer.initial(None, sh_degree=1)
    g = torch.Generator().manual_seed(1)
    params = {k: (v + 0.1 * torch.randn(v.shape, generator=g)).double() for k, v in params.items()}
    gs = GaussianSet(params, attrs)
    src = deformer.weight_source
    with torch.no_grad():  # a non-trivial correction and latent-weight grid
        src.correction.copy_(0.01 * torch.randn(src.correction.shape, generator=g))
        src.extra.add_(0.01 * torch.randn(src.extra.shape, generator=g))
    terms = deformer.regularisers(gs, None, torch.ones(len(gs), dtype=torch.bool))
    corr, extra = src.correction.detach().double()[None], src.extra.detach().double()[None]
    expected = {"voxel_tv": 0.3 * gart_tv(corr), "voxel_correction": 0.3 * gart_mag(corr),
                "latent_tv": 0.5 * gart_tv(extra), "latent_magnitude": 0.3 * gart_mag(extra)}  # fmt: skip
    stds = gart_knn_std(params["means"], params["quats"], params["scales"].exp(), torch.sigmoid(params["opacities"]),
                        params["sh_dc"].flatten(1), params["sh_rest"].flatten(1), 3)  # fmt: skip
    expected |= {f"knn_std_{a}": 0.001 * v for a, v in zip(("q", "s", "o", "color", "sh"), stds)}
    expected["small_scale"] = 0.05 * torch.mean(params["scales"].exp().max(dim=1).values ** 2)
    assert set(terms) == set(expected)
    for name, value in expected.items():
        torch.testing.assert_close(terms[name].double(), value, rtol=1e-5, atol=1e-12, msg=name)
    # At SH degree 0 GART's SH term is zero: no term.
    params0 = {**params, "sh_rest": params["sh_rest"][:, :0]}
    assert "knn_std_sh" not in deformer.regularisers(GaussianSet(params0, attrs), None, torch.ones(len(gs), dtype=torch.bool))


def test_diffusion_pass_is_garts():
    g = torch.Generator().manual_seed(2)
    grid = torch.rand(5, 6, 7, 8, generator=g, dtype=torch.float64)
    grid = grid / grid.sum(0, keepdim=True)
    ours = grid
    for _ in range(3):
        ours = sw.diffusion_pass(ours)
    torch.testing.assert_close(ours, gart_diffuse(grid[None], 3)[0], rtol=0, atol=1e-12)
    assert not torch.allclose(ours[:, 1:-1, 1:-1, 1:-1], grid[:, 1:-1, 1:-1, 1:-1], atol=1e-3)  # it did smooth
    torch.testing.assert_close(ours[:, 0], grid[:, 0] / grid[:, 0].sum(0))  # boundary cells only renormalised


def test_base_grid_is_garts(body):
    verts = body(betas=torch.zeros(1, 10), body_pose=canonical_body_pose("da", 24)).vertices[0].detach()
    W = body.lbs_weights.detach()
    shape = (4, 16, 16)
    bounds = sw.Bounds.gart(verts.float(), 4)
    ours = sw.diffused_weight_grid(bounds, shape, verts.float(), W.float(), 30, 2)  # [J, D, H, W]
    ref_nodes = gart_nodes(verts.double(), *shape)
    torch.testing.assert_close(bounds.nodes(shape).double(), ref_nodes, rtol=0, atol=1e-6)
    ref = gart_idw(ref_nodes, verts.double(), W.double(), 30).T.reshape(1, -1, *shape)
    torch.testing.assert_close(ours.double(), gart_diffuse(ref, 2)[0], rtol=0, atol=1e-5)
    # A lookup at a node returns that node's value (grid_sample with align_corners=True).
    vw = voxel(verts.float(), W.float(), resolution=16, smoothing=2)
    with torch.no_grad():
        at_nodes = vw(bounds.nodes(shape))
    torch.testing.assert_close(at_nodes, vw.base.reshape(W.shape[1], -1).T, rtol=0, atol=1e-5)


def test_voxel_weights_are_left_unnormalised(body):
    verts, W = body(betas=torch.zeros(1, 10)).vertices[0].detach(), body.lbs_weights.detach()
    vw = voxel(verts, W, resolution=16, smoothing=2, latent_bones=2)
    with torch.no_grad():
        vw.correction.fill_(0.01)
        w = vw(verts)
    J = W.shape[1]
    torch.testing.assert_close(w.sum(-1), torch.full((len(verts),), 1 + 0.01 * J + 2e-4), rtol=0, atol=1e-5)


def gart_voxel_lookup(base, correction, extra, xyz, offset, scale, ratio):
    """VoxelDeformer.forward: grid_sample of cat(base + correction, extra) at the normalised
    canonical positions, whose z is scaled by the grid's H/D ratio. [N, J + K]"""
    x = (xyz - offset) / scale
    x = torch.cat([x[:, :2], x[:, 2:] * ratio], 1)
    vol = torch.cat([base + correction, extra], 0)[None]
    w = F.grid_sample(vol, x[None, :, None, None], align_corners=True, mode="bilinear", padding_mode="border")
    return w[0, :, :, 0, 0].T


def test_voxel_weights_and_their_gradients_are_garts_lookup(body):
    """Values and gradients w.r.t. the positions, the correction and the latent channels.

    GART's positions are parameters that the lookup differentiates through, base grid
    included: moving a Gaussian changes the bones it follows.
    """
    verts, W = body(betas=torch.zeros(1, 10)).vertices[0].detach(), body.lbs_weights.detach()
    vw = voxel(verts, W, resolution=16, smoothing=2, latent_bones=3)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        vw.correction.copy_(0.05 * torch.randn(vw.correction.shape, generator=g))
        vw.extra.copy_(0.05 * torch.randn(vw.extra.shape, generator=g))
    # Points inside the box and beyond it (border padding), on the body and off it.
    lo, hi = verts.min(0).values, verts.max(0).values
    xyz = (lo + (hi - lo) * (1.4 * torch.rand(300, 3, generator=g) - 0.2)).requires_grad_(True)
    upstream = torch.randn(300, W.shape[1] + 3, generator=g)
    got = vw(xyz)
    (got * upstream).sum().backward()

    b = vw.bounds
    ref_x = xyz.detach().double().requires_grad_(True)
    corr, extra = vw.correction.detach().double().requires_grad_(True), vw.extra.detach().double().requires_grad_(True)
    ref = gart_voxel_lookup(vw.base.double(), corr, extra, ref_x, b.centre.double(), b.half_size[0].double(),
                            b.half_size[0].double() / b.half_size[2].double())  # fmt: skip
    (ref * upstream.double()).sum().backward()
    torch.testing.assert_close(got.double(), ref, rtol=0, atol=1e-5)
    torch.testing.assert_close(xyz.grad.double(), ref_x.grad, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(vw.correction.grad.double(), corr.grad, rtol=0, atol=1e-5)
    torch.testing.assert_close(vw.extra.grad.double(), extra.grad, rtol=0, atol=1e-5)
    assert ref_x.grad.abs().max() > 1.0  # the base's own slope reaches the positions


def interpolation_bound(verts: np.ndarray, weights: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """Per vertex, half the largest L1 distance of its weights to those of any vertex within its reach. [V]"""
    tree = cKDTree(verts)
    return np.array([0.5 * np.abs(weights[tree.query_ball_point(v, r)] - w).sum(1).max()
                     for v, w, r in zip(verts, weights, reach)])  # fmt: skip


def test_voxel_weights_at_the_vertices_are_the_bodys_within_the_interpolation_error(body):
    """The base grid without diffusion, looked up at the body's own vertices (GART's 16×64×64 grid).

    Tolerance, per vertex: a lookup is a convex combination of the 8 corner nodes of its
    cell (within one cell diagonal δ); each node's value is a convex combination of its 30
    nearest vertices, which lie within r₃₀(v) + δ of the node. So every contribution comes
    from a vertex u with |u − v| ≤ 2δ + r₃₀(v), and the error ½‖w(v) − w_v‖₁ is at most the
    largest ½‖w_u − w_v‖₁ over them (the L1 distance is convex). A lookup whose axes were
    mixed up breaks that bound.
    """
    verts = body(betas=torch.zeros(1, 10), body_pose=canonical_body_pose("da", 24)).vertices[0].detach().float()
    W = body.lbs_weights.detach().float()
    vw = voxel(verts, W, resolution=64, smoothing=0)
    with torch.no_grad():
        got = vw(verts).double()
    error = (0.5 * (got - W.double()).abs().sum(1)).numpy()
    cell = 2 * vw.bounds.half_size.double() / torch.tensor([63.0, 63.0, 15.0], dtype=torch.float64)
    v, w = verts.double().numpy(), W.double().numpy()
    reach = (2 * float(cell.norm()) + cKDTree(v).query(v, k=30)[0][:, -1]) * (1 + 1e-9)
    bound = interpolation_bound(v, w, reach)
    assert (error <= bound + 1e-5).all()
    torch.testing.assert_close(got.sum(1), torch.ones(len(v), dtype=torch.float64), rtol=0, atol=1e-5)
    with torch.no_grad():  # the same lookup with x and z exchanged violates the bound
        u = vw.bounds.normalise(verts)
        swapped = sw.sample_grid(vw.base, u[:, [2, 1, 0]]).double()
    assert ((0.5 * (swapped - W.double()).abs().sum(1)).numpy() > bound + 1e-5).any()


def test_canonical_poses_are_the_official_ones():
    """body_pose (69 values, joint-major): GART model_utils da_pose, HUGS get_vitruvian_verts,
    GauHuman's big pose (its 72-value indices 5, 8, 23, 26 less the 3 of global_orient)."""
    official = {"da": {2: math.pi / 6, 5: -math.pi / 6}, "star": {2: 1.0, 5: -1.0},
                "big": {2: math.pi / 4, 5: -math.pi / 4, 20: -math.pi / 6, 23: math.pi / 6}}  # fmt: skip
    for name, values in official.items():
        expected = torch.zeros(69)
        for index, angle in values.items():
            expected[index] = angle
        torch.testing.assert_close(canonical_body_pose(name, 24)[0], expected, msg=name)


# -- HUGS ------------------------------------------------------------------------------------


def hugs_topk(lbs_weights, points, template_points, K=6):
    """smpl_lbsweight_top_k for one batch, with brute-force neighbours (squared distances, as knn_points)."""
    dists, idxs = (torch.cdist(points, template_points) ** 2).topk(K, largest=False)
    weight_std = 0.1
    weight_std2 = 2.0 * weight_std**2
    xyz_neighbs_lbs_weight = lbs_weights[idxs]
    xyz_neighbs_weight_conf = torch.exp(
        -torch.sum(torch.abs(xyz_neighbs_lbs_weight - xyz_neighbs_lbs_weight[..., 0:1, :]), dim=-1) / weight_std2)
    xyz_neighbs_weight_conf = torch.gt(xyz_neighbs_weight_conf, 0.9).double()
    xyz_neighbs_weight = torch.exp(-dists)
    xyz_neighbs_weight *= xyz_neighbs_weight_conf
    xyz_neighbs_weight = xyz_neighbs_weight / xyz_neighbs_weight.sum(-1, keepdim=True)
    return torch.sum(xyz_neighbs_weight.unsqueeze(-1) * xyz_neighbs_lbs_weight, dim=1)


def test_hugs_weight_target_is_the_gated_top_k(body):
    verts, W = body(betas=torch.zeros(1, 10)).vertices[0].detach().double(), body.lbs_weights.detach().double()
    g = torch.Generator().manual_seed(3)
    x = verts[torch.randint(len(verts), (400,), generator=g)] + 0.02 * torch.randn(400, 3, generator=g, dtype=torch.float64)
    ours = sw.topk_weights(cKDTree(verts.numpy()), W, x, 6)
    ref = hugs_topk(W, x, verts)
    torch.testing.assert_close(ours, ref, rtol=0, atol=1e-10)
    plain = W[torch.cdist(x, verts).topk(6, largest=False).indices].mean(1)
    assert (ours - plain).abs().max() > 0.05  # the gate and the blend matter on this body


def test_hugs_weight_loss_uses_the_target(body):
    deformer = prepared(body, preset("hugs", "init_count=0", "weights.resolution=16", "weights.channels=4",
                                     "weights.prefit_steps=2"))  # fmt: skip
    params, attrs = deformer.initial(None, sh_degree=0)
    gs = GaussianSet(params, attrs)
    term = deformer.regularisers(gs, None, torch.ones(len(gs), dtype=torch.bool))["lbs"]
    verts, W = deformer.canon_vertices.double(), body.lbs_weights.detach().double()
    with torch.no_grad():
        pred = deformer.weight_source(gs["means"]).double()  # read at _xyz
        at = deformer.canonical(gs).means.double()  # the target at gs_xyz = _xyz + xyz_offsets
    expected = 1000.0 * F.mse_loss(pred, hugs_topk(W, at, verts))
    torch.testing.assert_close(term.detach().double(), expected, rtol=1e-5, atol=1e-9)


def test_hugs_deformation_head_is_decoders_py():
    """DeformationDecoder (posedirs disabled): Linear-GELU-Linear-GELU, weight-normed Linear,
    GELU, Linear to 24, GELU; then HUGS's softmax(· / 0.1)."""
    torch.manual_seed(4)
    dec = sw.SkinningDecoder(96, 24, 128).double()
    x = torch.randn(50, 96, dtype=torch.float64)
    lin = [m for m in dec.net if isinstance(m, torch.nn.Linear)]
    wn = dec.skinning_linear.parametrizations.weight
    g_, v_ = wn.original0, wn.original1  # weight_norm(dim=0): W = g · v / ‖v‖ per output row
    weight = g_ * v_ / v_.norm(dim=1, keepdim=True)
    h = F.gelu(lin[1](F.gelu(lin[0](x))))
    h = F.gelu(h @ weight.T + dec.skinning_linear.bias)
    ref = F.gelu(dec.skinning(h))
    torch.testing.assert_close(dec(x), ref, rtol=0, atol=1e-12)
    assert sw.TriplaneWeights.temperature == 0.1


def test_subdivision_reaches_the_count():
    ico = trimesh.creation.icosphere(2)
    v, f = np.asarray(ico.vertices), np.asarray(ico.faces)
    full_v, _ = trimesh.remesh.subdivide(v, f)
    np.testing.assert_array_equal(subdivide_to_count(v, f, len(full_v))[0], full_v)  # 162 → 642: one subdivision
    for target in (200, 500, 1000):
        got, _ = subdivide_to_count(v, f, target)
        assert target - 2 <= len(got) <= target
        assert len(np.unique(got.round(9), axis=0)) == len(got)  # no vertex twice
        np.testing.assert_array_equal(got[: len(v)], v)  # the mesh's own vertices stay
    assert len(subdivide_to_count(v, f, 100)[0]) == len(v)
    # SMPL (6,890 vertices, 13,776 faces, 20,664 edges) reaches HUGS's 110,210 by two subdivisions.
    v1, e1 = 6890 + 20664, 2 * 20664 + 3 * 13776
    assert preset("hugs")["init_count"] == v1 + e1 == 110210


# -- GauHuman --------------------------------------------------------------------------------


def test_gauhuman_offset_mlp_is_the_official_network():
    """LBSOffsetDecoder: Conv1d 63→128, 128→128, 128→128, then (128 + 63)→128 after the skip
    at layer 2, ReLU after each, Conv1d 128→24; default init (not zeroed)."""
    torch.manual_seed(5)
    net = sw.OffsetNet(63, 24).double()
    convs = [torch.nn.Conv1d(a.in_features, a.out_features, 1).double() for a in [*net.hidden, net.out]]
    with torch.no_grad():
        for conv, lin in zip(convs, [*net.hidden, net.out]):
            conv.weight.copy_(lin.weight[..., None])
            conv.bias.copy_(lin.bias)
    features = torch.randn(1, 63, 40, dtype=torch.float64)
    z = features
    for i, layer in enumerate(convs[:-1]):
        z = torch.relu(layer(z))
        if i in [2]:
            z = torch.cat((features, z), dim=1)
    ref = convs[-1](z)[0].T
    torch.testing.assert_close(net(features[0].T), ref, rtol=0, atol=1e-12)
    bound = 1 / math.sqrt(128)  # PyTorch's default: U(±1/√fan_in)
    assert 0.5 * bound < net.out.weight.abs().max() <= bound and net.out.bias.abs().max() > 0


# -- initial colours --------------------------------------------------------------------------


def test_initial_colours_are_the_official_ones(body):
    """SH DC coefficients: GART zeros; HUGS 0.5 (it writes the colour 0.5 into the SH slot);
    GauHuman RGB2SH(127/255) (U(0,1)/255 as SH, through SH2RGB and a uint8 ply); GaussianAvatars
    U(0, 1)/255 as SH."""
    official = {"gart": 0.0, "hugs": 0.5, "gauhuman": (127 / 255 - 0.5) / SH_C0}
    small = {"gart": ["weights.resolution=16", "weights.smoothing=1"],
             "hugs": ["init_count=0", "weights.resolution=8", "weights.channels=2", "weights.prefit_steps=0"],
             "gauhuman": []}  # fmt: skip
    for name, sh in official.items():
        deformer = prepared(body, preset(name, *small[name]))
        params, _ = deformer.initial(None, sh_degree=0)
        dc = deformer._targets["sh"][:, :1] if name == "hugs" else params["sh_dc"]  # HUGS: the heads' fit target
        torch.testing.assert_close(dc.double(), torch.full_like(dc.double(), sh), rtol=0, atol=1e-6, msg=name)
    tb = DEFORMERS.build(preset("triangle_binding"), body=body)
    params, _ = tb.initial(body(betas=torch.zeros(1, 10)), sh_degree=0)
    assert 0 <= params["sh_dc"].min() and params["sh_dc"].max() < 1 / 255 and params["sh_dc"].std() > 0


def test_gart_adds_the_global_translation_once(body):
    """GART: μ = Σ(w·T)·μ_c + trans, with weights that need not sum to one."""
    deformer = prepared(body, preset("gart", "weights.resolution=16", "weights.smoothing=1"))
    params, attrs = deformer.initial(None, sh_degree=1)
    gs = GaussianSet(params, attrs)
    with torch.no_grad():
        deformer.weight_source.correction.fill_(0.02)  # weights sum to 1 + 24·0.02 + 4·1e-4
        pose = {"betas": torch.zeros(1, 10), "body_pose": 0.3 * torch.ones(1, 69), "global_orient": torch.tensor([[0.1, 0.4, 0.0]])}
        transl = torch.tensor([[0.3, -0.2, 1.5]])
        moved = deformer(gs, body(**pose, transl=transl)).means
        still = deformer(gs, body(**pose)).means
    torch.testing.assert_close(moved - still, transl.expand_as(moved), rtol=0, atol=1e-5)


def test_hugs_initial_scale_is_its_loop_over_trimesh_edges():
    """hugs_trimlp.py::initialize, written out: for each vertex, the edges of trimesh's
    edges_unique that touch it; ``edges[selected][0]`` and ``[1]`` are the first two of them."""
    from avatarkit.deformers.lbs import first_edge_pair_distance

    mesh = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(0)
    v = np.asarray(mesh.vertices) * rng.uniform(0.8, 1.2, (len(mesh.vertices), 1))
    f = np.asarray(mesh.faces)
    edges = trimesh.Trimesh(vertices=v, faces=f, process=False).edges_unique
    expected = np.zeros(len(v))
    for i in range(len(v)):
        selected = edges[np.any(edges == i, axis=-1)]
        expected[i] = np.linalg.norm(v[selected[0]] - v[selected[1]], axis=-1).max()
    np.testing.assert_allclose(first_edge_pair_distance(v, f), expected, rtol=1e-12)
    assert compose_group("deformer", "hugs")["init_scale"] == "edge_pairs"
