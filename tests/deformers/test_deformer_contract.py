"""Contract of every deformer on a small SMPL-layout body: identity at the canonical pose,
N and order kept (permutation-equivariant), finite and nonzero gradients for every
trainable tensor; and the per-method building blocks against hand computations."""

from __future__ import annotations

import math

import pytest
import torch

from avatarkit.body_models import build as build_body
from avatarkit.body_models.files import write_smpl
from avatarkit.body_models.lbs import rodrigues, skin
from avatarkit.deformers import DEFORMERS
from avatarkit.deformers.lbs import canonical_body_pose
from avatarkit.deformers.pose_networks import PoseRefiner, local_transforms
from avatarkit.errors import AvatarkitError
from avatarkit.gaussians import GaussianSet
from avatarkit.rotations import quat_to_rotmat

#: Small, fast settings per entry and variant (id → (registry name, config)).
VARIANTS = {
    "triangle_binding": ("triangle_binding", {}),
    "triangle_binding-barycentric-floaters": ("triangle_binding", {"parameterisation": "barycentric",
                                                                   "floater_threshold": 1e-4, "floater_width": 8}),
    "lbs-nearest-offsets-refiner": ("lbs", {"weights": {"name": "nearest", "offsets": True}, "pose_refiner": True,
                                            "canonical_pose": "big"}),
    "lbs-voxel-latent": ("lbs", {"weights": {"name": "voxel", "resolution": 16, "smoothing": 2, "latent_bones": 2,
                                             "tv": 0.3, "magnitude": 0.3, "latent_tv": 0.5, "latent_magnitude": 0.3},
                                 "canonical_pose": "da", "sh_in_frame": True,
                                 **{f"knn_std_{a}": 0.01 for a in ("q", "s", "o", "color", "sh")},
                                 "small_scale": 0.05}),
    "lbs-triplane": ("lbs", {"weights": {"name": "triplane", "resolution": 16, "channels": 4, "prefit_steps": 5},
                             "canonical_pose": "star", "shape_output": "quaternion", "lbs_loss": 1000.0}),
    "pose_residual": ("pose_residual", {"residual_width": 16}),
    "tet_cage": ("tet_cage", {"cage_vertices": 120}),
}  # fmt: skip


@pytest.fixture(scope="module")
def body(tmp_path_factory):
    path = write_smpl(tmp_path_factory.mktemp("smpl") / "SMPL_NEUTRAL.npz", fmt="npz")
    return build_body("smpl", model_path=str(path))


def make(body, variant):
    name, cfg = VARIANTS[variant]
    deformer = DEFORMERS.build({"name": name, **cfg}, body=body)
    shape = {"betas": torch.full((1, 10), 0.3)}
    deformer.prepare(shape)
    params, attrs = deformer.initial(body(**shape), sh_degree=1)
    return deformer, GaussianSet(params, attrs), shape


def canonical_args(variant, shape):
    name, cfg = VARIANTS[variant]
    pose = canonical_body_pose(cfg.get("canonical_pose", "rest"), 24)
    return {**shape, **({} if pose is None else {"body_pose": pose})}


def flat(gs) -> torch.Tensor:
    """Every output of a world-space Gaussian batch side by side. [N, ·]"""
    parts = [gs.means, gs.covariances().flatten(1), gs.opacities[:, None], gs.sh.flatten(1)]
    if gs.sh_frames is not None:
        parts.append(gs.sh_frames.flatten(1))
    return torch.cat(parts, 1)


@pytest.mark.parametrize("variant", [v for v in VARIANTS if not v.startswith("triangle_binding")])
def test_canonical_pose_is_identity(body, variant):
    deformer, gs, shape = make(body, variant)
    with torch.no_grad():
        out = deformer(gs, body(**canonical_args(variant, shape)))
    # Latent bones start within ~1e-3 of the root's transform and carry ~1e-4 weight.
    tol = 1e-4 if "latent" not in variant else 1e-3
    assert torch.allclose(out.means, gs["means"], atol=tol)
    frames = quat_to_rotmat(torch.nn.functional.normalize(gs["quats"], dim=-1))
    S2 = torch.diag_embed(gs["scales"].detach().exp() ** 2)
    expected = frames @ S2 @ frames.transpose(1, 2)
    assert torch.allclose(out.covariances(), expected, atol=tol * float(S2.max()) + 1e-9)


@pytest.mark.parametrize("variant", ["triangle_binding", "triangle_binding-barycentric-floaters"])
def test_triangle_binding_at_rest_puts_initial_gaussians_on_face_centroids(body, variant):
    deformer, gs, shape = make(body, variant)
    rest = body(**shape)
    with torch.no_grad():
        out = deformer(gs, rest)
    v, f = rest.vertices[0], body.faces
    assert torch.allclose(out.means, v[f].mean(1)[gs["binding"]], atol=1e-5)


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_outputs_keep_count_and_order(body, variant):
    deformer, gs, shape = make(body, variant)
    g = torch.Generator().manual_seed(1)
    pose = {**shape, "body_pose": 0.3 * torch.randn(1, 69, generator=g), "global_orient": torch.tensor([[0.2, 0.5, 0.1]])}
    posed = body(**pose)
    perm = torch.randperm(len(gs), generator=g)
    shuffled = GaussianSet({k: v[perm] for k, v in gs.params.items()}, {k: v[perm] for k, v in gs.attrs.items()})
    with torch.no_grad():
        a, b = flat(deformer(gs, posed)), flat(deformer(shuffled, posed))
    assert a.shape[0] == len(gs) and torch.isfinite(a).all()
    assert torch.allclose(a[perm], b, atol=1e-5)


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_gradients_reach_every_trainable_tensor(body, variant):
    deformer, gs, shape = make(body, variant)
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():  # move zero-initialised output layers off zero so every layer is connected
        for p in deformer.parameters():
            if p.requires_grad:
                p.add_(1e-2 * torch.randn(p.shape, generator=g))
        gs.params["means"].add_(1e-3 * torch.randn(gs["means"].shape, generator=g))
    posed = body(**shape, body_pose=0.3 * torch.randn(1, 69, generator=g))
    out = flat(deformer(gs, posed))
    loss = (out * torch.randn(out.shape, generator=g)).sum()
    visible = torch.ones(len(gs), dtype=torch.bool)
    loss = loss + sum(deformer.regularisers(gs, posed, visible).values(), torch.zeros(()))
    loss.backward()
    tensors = {**{f"gaussians.{k}": p for k, p in gs.params.items()},
               **{n: p for n, p in deformer.named_parameters() if not n.startswith("body.")}}  # fmt: skip
    for name, p in tensors.items():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_regularisers_are_present_where_configured(body):
    deformer, gs, shape = make(body, "lbs-voxel-latent")
    terms = deformer.regularisers(gs, body(**shape), torch.ones(len(gs), dtype=torch.bool))
    assert set(terms) == {"voxel_tv", "voxel_correction", "latent_tv", "latent_magnitude", "small_scale",
                          *(f"knn_std_{a}" for a in ("q", "s", "o", "color", "sh"))}  # fmt: skip
    deformer, gs, shape = make(body, "lbs-triplane")
    assert set(deformer.regularisers(gs, body(**shape), torch.ones(len(gs), dtype=torch.bool))) == {"lbs"}


def test_weight_loss_reuses_the_forward_decode_until_an_update(body):
    """HUGS: the k-NN weight loss reads the weights the forward decoded, not a second decode;
    any in-place update of the means or of the source's parameters decodes again."""
    deformer, gs, shape = make(body, "lbs-triplane")
    calls = []
    deformer.weight_source.register_forward_hook(lambda *_: calls.append(1))
    posed, visible = body(**shape), torch.ones(len(gs), dtype=torch.bool)
    loss = deformer(gs, posed).means.sum() + deformer.regularisers(gs, posed, visible)["lbs"]
    assert len(calls) == 1
    loss.backward()  # one graph through the shared weights: no "backward twice" error
    fresh = deformer.weight_source(gs["means"])
    torch.testing.assert_close(deformer.weights(gs["means"]), fresh)
    calls.clear()
    for tensor in (gs["means"], next(deformer.weight_source.parameters())):
        with torch.no_grad():
            tensor.add_(1e-3)
        W = deformer.weights(gs["means"])
        torch.testing.assert_close(W, deformer.weight_source(gs["means"]))
    assert len(calls) == 4  # a decode after each update, plus each reference decode
    with torch.no_grad():
        assert not deformer.weights(gs["means"]).requires_grad  # grad mode is part of the key


def test_skinning_a_canonical_gaussian_matches_a_hand_computed_transform(body):
    """A Gaussian at a body vertex with nearest weights moves exactly as LBS moves that vertex."""
    deformer, gs, shape = make(body, "pose_residual")
    g = torch.Generator().manual_seed(3)
    pose = {**shape, "body_pose": 0.4 * torch.randn(1, 69, generator=g), "transl": torch.tensor([[0.1, -0.2, 0.3]])}
    posed = body(**pose)
    with torch.no_grad():
        out = deformer(gs, posed)
    # Initial Gaussians sit on the canonical (rest) vertices; skinning them by their own
    # weights is SMPL's skinning without the pose correctives.
    expected = skin(posed.v_shaped, body.lbs_weights, posed.joint_transforms)[0]
    assert torch.allclose(out.means, expected, atol=1e-5)


def test_pose_refiner_rotates_about_the_joint():
    """A correction on a child joint moves it about its own rest position: the joint stays put."""
    parents = torch.tensor([-1, 0])
    joints = torch.tensor([[0.0, 0, 0], [1.0, 0, 0]])
    refiner = PoseRefiner(parents, joints, width=4)
    with torch.no_grad():
        last = [m for m in refiner.net if isinstance(m, torch.nn.Linear)][-1]
        last.bias.copy_(torch.tensor([0.0, 0.0, math.pi / 2]))  # 90° about z at joint 1
    A = torch.eye(4).repeat(2, 1, 1)
    out = refiner(A)
    point = torch.tensor([2.0, 0, 0, 1])  # one unit beyond joint 1 along x
    assert torch.allclose(out[1] @ point, torch.tensor([1.0, 1.0, 0, 1]), atol=1e-6)
    assert torch.allclose(out[1] @ torch.tensor([1.0, 0, 0, 1]), torch.tensor([1.0, 0, 0, 1]), atol=1e-6)
    assert torch.allclose(local_transforms(out, parents)[0], torch.eye(4))


def test_canonical_poses_spread_the_legs_symmetrically():
    for name in ("da", "star", "big"):
        pose = canonical_body_pose(name, 24).view(23, 3)
        assert pose[0, 2] == -pose[1, 2] and pose[0, 2] > 0, name
    assert canonical_body_pose("rest", 24) is None
    # a body without SMPL's legs (FLAME's 5 joints) keeps its rest pose
    assert all(canonical_body_pose(name, 5) is None for name in ("da", "star", "big"))
    with pytest.raises(AvatarkitError, match="canonical_pose must be one of"):
        canonical_body_pose("t-pose", 5)


def test_floaters_turn_about_the_face_point_below_them(body):
    """Only Gaussians higher than the threshold above their face move, and they keep their
    distance to the anchor point on the face."""
    deformer = DEFORMERS.build({"name": "triangle_binding", "parameterisation": "barycentric",
                                "floater_threshold": 0.3, "floater_width": 8}, body=body)  # fmt: skip
    shape = {"betas": torch.zeros(1, 10)}
    params, attrs = deformer.initial(body(**shape), sh_degree=0)
    params["means"][::2, 2] = 0.5  # every other Gaussian floats 0.5 k above its face
    gs = GaussianSet(params, attrs)
    posed = body(**shape, body_pose=0.2 * torch.ones(1, 69))
    with torch.no_grad():
        still = deformer(gs, posed)
        last = [m for m in deformer.floaters.head if isinstance(m, torch.nn.Linear)][-1]
        last.bias.copy_(torch.tensor([0.0, 0.0, 0.7]))
        turned = deformer(gs, posed)
    floating = torch.arange(len(gs)) % 2 == 0
    assert torch.allclose(turned.means[~floating], still.means[~floating])
    # The anchor: the barycentric point on the face (h = 0), where the floater turns about;
    # the network's output is its bias, so the turn is that axis-angle exactly.
    v = posed.vertices[0][body.faces[gs["binding"]]]  # [N, 3, 3]
    anchor = v.mean(1)
    R = rodrigues(torch.tensor([0.0, 0.0, 0.7]))
    expected = anchor + ((still.means - anchor) @ R.T)
    assert torch.allclose(turned.means[floating], expected[floating], atol=1e-5)
    assert (turned.means[floating] - still.means[floating]).norm(dim=-1).max() > 1e-3


@pytest.mark.parametrize("cfg,message", [({"init_color": "grey"}, "init_color must be 'random' or a grey level"),
                                         ({"init_color": 1.5}, "init_color must be 'random' or a grey level"),
                                         ({"init_count": -1}, "init_count must be ≥ 0"),
                                         ({"init_count": 100, "subdivisions": 1}, "init_count and deformer.subdivisions")])
def test_bad_initialisation_settings_fail_in_one_line(body, cfg, message):
    with pytest.raises(AvatarkitError, match=message):
        DEFORMERS.build({"name": "lbs", **cfg}, body=body)
