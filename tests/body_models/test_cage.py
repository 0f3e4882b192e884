"""The learned cage: coarse, skinned like its source, with trainable rest offsets."""

from __future__ import annotations

import torch

from avatarkit.body_models import build


def test_cage_follows_its_source(flame_files):
    cage = build("cage", source="flame", model_path=str(flame_files["npz"]), num_vertices=300)
    assert 150 <= cage.num_vertices <= 600 and cage.faces.max() < cage.num_vertices
    torch.testing.assert_close(cage.lbs_weights.sum(1), torch.ones(cage.num_vertices))
    inputs = dict(jaw_pose=torch.tensor([[0.3, 0.0, 0.0]]), neck_pose=torch.tensor([[0.0, 0.5, 0.0]]),
                  betas=torch.randn(1, 300), transl=torch.tensor([[0.1, 0.0, 0.0]]))  # fmt: skip
    out, body = cage(**inputs), cage.source(**inputs)
    torch.testing.assert_close(out.joint_transforms, body.joint_transforms)
    # every cage vertex stays close to the posed body (it is a mean of nearby body vertices)
    assert torch.cdist(out.vertices[0], body.vertices[0]).min(1).values.max() < 0.03


def test_offsets_are_the_only_trainable_state(flame_files):
    cage = build("cage", source="flame", model_path=str(flame_files["npz"]), num_vertices=200)
    assert [name for name, _ in cage.named_parameters()] == ["offsets"]
    assert list(cage.state_dict()) == ["offsets"]
    out = cage(expression=torch.randn(2, 100))
    out.vertices.square().sum().backward()
    assert cage.offsets.grad is not None and cage.offsets.grad.abs().sum() > 0
    with torch.no_grad():
        cage.offsets[0] = torch.tensor([0.0, 0.01, 0.0])
    moved = cage()
    torch.testing.assert_close(moved.v_shaped[0, 0] - cage.v_template[0], torch.tensor([0.0, 0.01, 0.0]))
