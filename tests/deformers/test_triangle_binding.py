import math
from types import SimpleNamespace

import torch

from avatarkit.deformers.triangle_binding import TriangleBinding, face_frames
from avatarkit.gaussians import GaussianSet
from avatarkit.rotations import axis_angle_to_rotmat, quat_to_rotmat


def tiny_mesh():
    verts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float64)
    faces = torch.tensor([[0, 1, 2], [0, 3, 1], [1, 3, 2]])
    return verts, faces


def test_face_frame_matches_the_definition():
    verts, faces = tiny_mesh()
    T, R, k = face_frames(verts, faces)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-12)
    # Face 0 lies in z=0 with v0->v1 along +x: axes x, normal +z, then -norm(z × x) = -y.
    assert torch.allclose(R[0][:, 0], torch.tensor([1.0, 0, 0], dtype=torch.float64))
    assert torch.allclose(R[0][:, 1], torch.tensor([0.0, 0, 1], dtype=torch.float64))
    assert torch.allclose(R[0][:, 2], torch.tensor([0.0, -1, 0], dtype=torch.float64))
    assert math.isclose(float(k[0]), 0.5 * (1 + 1), rel_tol=1e-12)
    assert torch.allclose(T[0], torch.tensor([1 / 3, 1 / 3, 0], dtype=torch.float64))


def build():
    verts, faces = tiny_mesh()
    body = torch.nn.Module()
    body.register_buffer("faces", faces)
    deformer = TriangleBinding(TriangleBinding.Config(), body)
    params, attrs = deformer.initial(SimpleNamespace(vertices=verts[None]), sh_degree=1)
    return verts, deformer, GaussianSet(params, attrs)


def test_rest_gaussians_sit_on_centroids_with_scale_k():
    verts, deformer, gs = build()
    out = deformer(gs, SimpleNamespace(vertices=verts[None]))
    T, R, k = face_frames(verts, deformer.body.faces)
    assert torch.allclose(out.means, T)
    assert torch.allclose(out.scales, k.expand(-1, 3))
    assert torch.allclose(quat_to_rotmat(out.quats), R, atol=1e-12)
    assert out.sh.shape == (3, 4, 3)


def test_rigid_motion_of_the_mesh_moves_gaussians_rigidly():
    verts, deformer, gs = build()
    with torch.no_grad():
        gs["means"].copy_(torch.randn(3, 3, dtype=torch.float64) * 0.3)
        gs["quats"].copy_(torch.randn(3, 4, dtype=torch.float64))
    Q = axis_angle_to_rotmat(torch.tensor([0.3, -0.7, 0.2], dtype=torch.float64))
    t = torch.tensor([0.5, 1.0, -2.0], dtype=torch.float64)
    a = deformer(gs, SimpleNamespace(vertices=verts[None]))
    b = deformer(gs, SimpleNamespace(vertices=(verts @ Q.T + t)[None]))
    assert torch.allclose(b.means, a.means @ Q.T + t, atol=1e-10)
    assert torch.allclose(quat_to_rotmat(b.quats), Q @ quat_to_rotmat(a.quats), atol=1e-10)
    assert torch.allclose(b.scales, a.scales, atol=1e-12)


def test_gradients_reach_every_parameter_and_the_vertices():
    verts, deformer, gs = build()
    verts = verts.clone().requires_grad_(True)
    out = deformer(gs, SimpleNamespace(vertices=verts[None]))
    (out.means.sum() + out.quats.square().sum() + out.scales.sum() + out.opacities.sum() + out.sh.sum()).backward()
    for name, p in gs.params.items():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert torch.isfinite(verts.grad).all() and verts.grad.abs().sum() > 0


def test_a_barycentric_gaussian_rises_along_its_face_normal():
    """Barycentric binding: (a, b, h) sits at v0 + a(v1 − v0) + b(v2 − v0) + k·h·n, n the face's
    unit normal (face 0 of the tiny mesh lies in z = 0 and faces +z, k = 1)."""
    verts, faces = tiny_mesh()
    body = torch.nn.Module()
    body.register_buffer("faces", faces)
    deformer = TriangleBinding(TriangleBinding.Config(parameterisation="barycentric"), body)
    params, attrs = deformer.initial(SimpleNamespace(vertices=verts[None]), sh_degree=1)
    gs = GaussianSet(params, attrs)
    with torch.no_grad():
        gs["means"].copy_(torch.tensor([1 / 3, 1 / 3, 1.0], dtype=torch.float64).expand(3, 3))
    out = deformer(gs, SimpleNamespace(vertices=verts[None]))
    assert torch.allclose(out.means[0], torch.tensor([1 / 3, 1 / 3, 1.0], dtype=torch.float64), atol=1e-12)
