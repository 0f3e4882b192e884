"""The optional Anny entry and the Anny-derived model files (skipped without ``anny``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("anny")

from avatarkit.body_models import build  # noqa: E402
from avatarkit.body_models.files import default_model_file  # noqa: E402
from avatarkit.body_models.lbs import skin  # noqa: E402
from avatarkit.body_models.model_file import load_model_file  # noqa: E402
from avatarkit.body_models.regions import REGIONS, REGIONS_KEY  # noqa: E402


@pytest.fixture(scope="module")
def head():
    return build("anny", topology="head", facial_actions=True)


def test_anny_head_interface(head):
    assert (head.num_vertices, head.num_joints, len(head.expression_labels)) == (4538, 64, 52)
    g = torch.Generator().manual_seed(0)
    inputs = dict(phenotype=torch.rand(2, 6, generator=g), expression=0.5 * torch.rand(2, 52, generator=g),
                  body_pose=0.2 * torch.randn(2, 63 * 3, generator=g), transl=torch.randn(2, 3, generator=g))  # fmt: skip
    for v in inputs.values():
        v.requires_grad_()
    out = head(**inputs)
    assert out.vertices.shape == (2, 4538, 3) and out.joint_transforms.shape == (2, 64, 4, 4)
    # joint_transforms are what LBS blends: skinning the rest shape with them gives the output
    torch.testing.assert_close(skin(out.v_shaped, head.lbs_weights, out.joint_transforms), out.vertices, atol=1e-5, rtol=0)
    out.vertices.square().sum().backward()
    assert all(v.grad is not None and v.grad.abs().sum() > 0 for v in inputs.values())


def test_anny_rest_is_the_template_in_smpl_frame(head):
    out = head()
    torch.testing.assert_close(out.vertices[0], head.v_template)
    eye_l, eye_r = out.joints[0, head.joint_names.index("eye.L")], out.joints[0, head.joint_names.index("eye.R")]
    assert eye_l[0] > eye_r[0], "subject's left is +x"
    assert out.joints[0, head.joint_names.index("head"), 1] > out.joints[0, 0, 1], "y is up"


@pytest.mark.parametrize("kind,joints", [("flame", 5), ("smpl", 24)])
def test_anny_derived_files(kind, joints):
    path = default_model_file(kind)
    assert "anny" in path.name
    data = load_model_file(path, joints)
    labels = np.asarray(data[REGIONS_KEY])
    assert labels.shape == (data["v_template"].shape[0],)
    for region in ("skin", "hair", "eyes", "lips"):
        assert (labels == REGIONS[region]).any(), region
    model = build(kind, model_path=str(path))
    out = model(betas=torch.randn(2, model.num_betas) * 0.5)
    assert torch.isfinite(out.vertices).all()
