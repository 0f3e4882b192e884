"""The body-model interface: registry, argument forms, outputs, dtypes."""

from __future__ import annotations

import pytest
import torch

from avatarkit.body_models import BODY_MODELS, build
from avatarkit.body_models.lbs import kinematic_chain, level_order, rodrigues, tree_levels
from avatarkit.errors import AvatarkitError


@pytest.fixture(scope="module")
def flame(flame_files):
    return build("flame", model_path=str(flame_files["npz"]))


@pytest.fixture(scope="module")
def smpl(smpl_files):
    return build("smpl", model_path=str(smpl_files["npz"]))


def test_registry_and_build_agree(flame_files):
    a = BODY_MODELS.build({"name": "flame", "model_path": str(flame_files["npz"]), "num_betas": 20})
    b = build("flame", model_path=str(flame_files["npz"]), num_betas=20)
    assert type(a) is type(b) and a.num_betas == b.num_betas == 20
    assert {"flame", "smpl"} <= set(BODY_MODELS.names())
    with pytest.raises(AvatarkitError, match="unknown key"):
        build("flame", model_path=str(flame_files["npz"]), num_shape=3)


def test_attributes(flame, smpl):
    for model, J in ((flame, 5), (smpl, 24)):
        V = model.num_vertices
        assert model.num_joints == J == len(model.joint_names)
        assert model.faces.dtype == torch.long and model.faces.shape[1] == 3
        assert model.lbs_weights.shape == (V, J) and model.parents.tolist()[0] == -1
        assert model.v_template.shape == (V, 3)
        assert not model.state_dict(), "buffers come from the model file, not checkpoints"
    assert flame.joint_names == ["global", "neck", "jaw", "left_eye", "right_eye"]


def test_declared_parameters_are_the_forward_arguments(flame, smpl):
    """``parameters_spec`` is what callers read instead of the signature: it must be the signature."""
    import inspect

    for model in (flame, smpl):
        spec = model.parameters_spec()
        assert [p.name for p in spec] == list(inspect.signature(model.forward).parameters)
        model(**{p.name: torch.full((1, p.size), 0.01) for p in spec})  # every declared size is accepted
        for p in spec:
            if p.kind != "offset":  # a static offset may cover fewer vertices
                with pytest.raises(AvatarkitError, match=p.name):
                    model(**{p.name: torch.zeros(1, p.size + 1)})
    assert smpl.shape_names() == flame.shape_names() == ["betas"]
    assert flame.parameter_size("expression") == flame.num_expression and smpl.parameter_size("expression") == 0


def test_defaults_are_the_rest_pose(flame):
    out = flame()
    assert out.vertices.shape == (1, flame.num_vertices, 3)
    torch.testing.assert_close(out.vertices[0], flame.v_template)
    torch.testing.assert_close(out.v_shaped[0], flame.v_template)
    torch.testing.assert_close(out.joint_transforms, torch.eye(4).expand(1, 5, 4, 4))


def test_batch_broadcast_and_matrix_poses(flame):
    jaw = torch.tensor([[0.3, 0.0, 0.0], [0.1, 0.05, 0.0]])
    betas = torch.randn(1, flame.num_betas)
    a = flame(betas=betas, jaw_pose=jaw)
    b = flame(betas=betas.expand(2, -1), jaw_pose=rodrigues(jaw))  # [B, 3, 3] form
    torch.testing.assert_close(a.vertices, b.vertices)
    assert a.vertices.shape[0] == 2


def test_wrong_argument_shapes(smpl):
    with pytest.raises(AvatarkitError, match=r"'body_pose' must be axis-angle \[B, 69\]"):
        smpl(body_pose=torch.zeros(2, 60))
    with pytest.raises(AvatarkitError, match=r"'betas' must be \[B, 10\]"):
        smpl(betas=torch.zeros(2, 11))
    with pytest.raises(AvatarkitError, match="different batch sizes"):
        smpl(betas=torch.zeros(2, 10), transl=torch.zeros(3, 3))


def test_joint_transforms_map_rest_to_posed(smpl):
    """A maps rest-shaped points to posed ones: rest joints to posed joints, and LBS of
    the pose-corrected rest mesh with A is the output."""
    g = torch.Generator().manual_seed(3)
    out = smpl(betas=torch.randn(2, 10, generator=g), body_pose=0.4 * torch.randn(2, 69, generator=g),
               global_orient=torch.randn(2, 3, generator=g), transl=torch.randn(2, 3, generator=g))  # fmt: skip
    J_rest = torch.einsum("jv,bvk->bjk", smpl.J_regressor, out.v_shaped)  # [B, J, 3]
    homog = torch.cat([J_rest, torch.ones_like(J_rest[..., :1])], -1)[..., None]
    torch.testing.assert_close((out.joint_transforms @ homog)[..., :3, 0], out.joints, atol=1e-5, rtol=0)


def test_float64_keeps_file_precision(flame_files):
    import numpy as np

    model = build("flame", model_path=str(flame_files["npz"])).to(torch.float64)
    v = torch.as_tensor(np.load(flame_files["npz"])["v_template"])
    assert model.v_template.dtype == torch.float64
    assert torch.equal(model.v_template, v)
    assert model.float().v_template.dtype == torch.float32


def test_level_chain_matches_sequential_chain():
    """The level-by-level chain equals the textbook joint-by-joint recursion."""
    parents = torch.tensor([-1, 0, 0, 1, 1, 3, 2])
    g = torch.Generator().manual_seed(0)
    R = rodrigues(torch.randn(2, 7, 3, generator=g, dtype=torch.float64))
    j = torch.randn(2, 7, 3, generator=g, dtype=torch.float64)
    levels = tree_levels(parents)
    posed, A = kinematic_chain(R, j, parents, levels, level_order(levels))
    G = []
    for i in range(7):
        local = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
        local[:, :3, :3] = R[:, i]
        local[:, :3, 3] = j[:, i] - (j[:, parents[i]] if i else 0)
        G.append(local if i == 0 else G[parents[i]] @ local)
    G = torch.stack(G, 1)
    torch.testing.assert_close(posed, G[:, :, :3, 3])
    torch.testing.assert_close(A[..., :3, 3], G[:, :, :3, 3] - (G[:, :, :3, :3] @ j[..., None])[..., 0])


@pytest.mark.gradcheck
def test_skinning_gradcheck():
    from avatarkit.body_models.lbs import skin

    g = torch.Generator().manual_seed(0)
    parents = torch.tensor([-1, 0, 1])
    levels = tree_levels(parents)
    order = level_order(levels)
    w = torch.softmax(torch.randn(4, 3, generator=g, dtype=torch.float64), -1)

    def f(rotvec, joints, points):
        _, A = kinematic_chain(rodrigues(rotvec), joints, parents, levels, order)
        return skin(points, w, A)

    args = [torch.randn(1, 3, 3, generator=g, dtype=torch.float64).requires_grad_(),
            torch.randn(1, 3, 3, generator=g, dtype=torch.float64).requires_grad_(),
            torch.randn(1, 4, 3, generator=g, dtype=torch.float64).requires_grad_()]  # fmt: skip
    assert torch.autograd.gradcheck(f, args)
