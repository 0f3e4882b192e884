"""Anny driven by SMPL/FLAME parameters against the Anny-derived SMPL/FLAME files.

The Anny-derived files are made from Anny (``body_models/files/anny.py``): the same vertices, the joint
groups' summed weights, Anny's facial actions as expression blendshapes. Posing Anny
through ``params=smpl/flame`` must therefore give what the file gives under the
LinearBlendModel. Tolerance 1e-5 m: in float64 the two agree to 3e-7 m (measured), the
floor of the file's float32-rounded arrays; float32 arithmetic through Anny's ~15-level
bone chain on coordinates up to 2 m adds about 1e-6 m (measured ≤ 1.4e-6 m).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

pytest.importorskip("anny")

from avatarkit.body_models import anny as anny_module  # noqa: E402
from avatarkit.body_models import build  # noqa: E402
from avatarkit.body_models.files import anny as anny_files  # noqa: E402
from avatarkit.body_models.files import default_model_file, write_flame, write_smpl  # noqa: E402
from avatarkit.body_models.model_file import load_model_file  # noqa: E402
from avatarkit.errors import AvatarkitError  # noqa: E402
from avatarkit.paths import cache_dir  # noqa: E402

TOL = dict(atol=1e-5, rtol=0)


def random_pose(kind: str, B: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    if kind == "smpl":
        return dict(global_orient=0.5 * torch.randn(B, 3, generator=g), body_pose=0.4 * torch.randn(B, 69, generator=g),
                    transl=torch.randn(B, 3, generator=g))  # fmt: skip
    names = ("global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose")
    poses = {k: 0.3 * torch.randn(B, 3, generator=g) for k in names}
    actions = torch.rand(B, 44, generator=g)  # the file holds 44 facial actions, the rest zero
    return dict(poses, transl=0.1 * torch.randn(B, 3, generator=g), expression=torch.cat([actions, torch.zeros(B, 56)], 1))


@pytest.fixture(scope="module", params=["flame", "smpl"])
def pair(request):
    """Anny in a layout and the LinearBlendModel of the Anny-derived file of that layout."""
    kind = request.param
    path = str(default_model_file(kind))
    return kind, build("anny", params=kind, model_path=path), build(kind, model_path=path)


def test_layout_is_the_files(pair):
    kind, anny, ref = pair
    assert anny.topology == {"flame": "head", "smpl": "body"}[kind]
    assert anny.joint_names == ref.joint_names and torch.equal(anny.parents, ref.parents)
    assert torch.equal(anny.faces, ref.faces)
    torch.testing.assert_close(anny.lbs_weights, ref.lbs_weights, atol=1e-6, rtol=0)
    torch.testing.assert_close(anny.v_template, ref.v_template, **TOL)
    assert torch.equal(anny.vertex_regions, ref.vertex_regions)  # computed from Anny as the file's were


@pytest.mark.parametrize("shaped", [False, True])
def test_posing_anny_matches_the_anny_derived_file(pair, shaped):
    kind, anny, ref = pair
    inputs = random_pose(kind, 8, seed=1)
    if shaped:  # the file's shape space applies to Anny's vertices too (sizeable shapes: 1 std each)
        inputs["betas"] = torch.randn(8, ref.num_betas, generator=torch.Generator().manual_seed(2))
    out, expected = anny(**inputs), ref(**inputs)
    torch.testing.assert_close(out.vertices, expected.vertices, **TOL)
    torch.testing.assert_close(out.joints, expected.joints, atol=3e-5 if shaped else 1e-5, rtol=0)
    torch.testing.assert_close(out.joint_transforms, expected.joint_transforms, **TOL)
    torch.testing.assert_close(out.v_shaped, expected.v_shaped, **TOL)


def test_every_anny_bone_moves_with_its_joint(pair, monkeypatch):
    """Anny's own kinematics gives every bone of a group the group's transform (groups with
    several first bones too: toes, fingers), so skinning with Anny's 104/64 bones agrees."""
    kind, anny, ref = pair
    seen = {}
    original = anny_module.Anny._bone_transforms

    def spy(self, delta, rest_poses):
        seen["T"], _ = result = original(self, delta, rest_poses)
        return result

    monkeypatch.setattr(anny_module.Anny, "_bone_transforms", spy)
    out = anny(**random_pose(kind, 4, seed=3))
    T = seen["T"]  # Anny frame [B, K, 4, 4]
    group_T = T[:, anny.group_bone[anny.bone_group]]
    torch.testing.assert_close(T, group_T, atol=2e-6, rtol=0)
    # and Anny's own skinning with its bone weights lands on the output (eyeballs aside:
    # the file turns them rigidly with the eye joint, Anny gives them up to 3 % eyelid weight)
    rest = (out.v_shaped + anny.origin) @ anny.frame  # unshifted, Anny frame [B, V, 3]
    own = anny.model.get_skinned_vertices(rest, T) @ anny.frame.T - anny.origin  # [B, V, 3]
    moved = out.vertices - random_pose(kind, 4, seed=3)["transl"][:, None]
    eyes = anny.lbs_weights[:, 3:].sum(1) > 0.5 if kind == "flame" else torch.zeros(anny.num_vertices, dtype=torch.bool)
    torch.testing.assert_close(own[:, ~eyes], moved[:, ~eyes], **TOL)


def test_gradients_reach_every_argument(pair):
    kind, anny, ref = pair
    inputs = random_pose(kind, 2, seed=4)
    inputs["betas"] = torch.zeros(2, ref.num_betas)
    for v in inputs.values():
        v.requires_grad_()
    anny(**inputs).vertices.square().sum().backward()
    for name, v in inputs.items():
        grad = v.grad if name != "expression" else v.grad[:, :44]
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0, name


def test_each_layout_takes_smplx_arguments(pair):
    """Each layout declares its own fixed arguments: smplx's names first, Anny's shape after."""
    kind, anny, _ = pair
    smplx_names = {"smpl": ["betas", "global_orient", "body_pose", "transl"],
                   "flame": ["betas", "expression", "global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose",
                             "transl", "static_offset"]}[kind]  # fmt: skip
    assert anny.parameter_names() == [*smplx_names, "phenotype", "local_changes"]
    assert anny.shape_names() == ["betas", "phenotype", "local_changes"]
    anny(**{p.name: torch.zeros(1, p.size) for p in anny.parameters_spec() if p.name != "static_offset"})
    wrong = {"flame": {"body_pose": torch.zeros(1, 69)}, "smpl": {"jaw_pose": torch.zeros(1, 3)}}[kind]
    with pytest.raises(TypeError, match=next(iter(wrong))):
        anny(**wrong)


def test_flame_static_offset_on_annys_vertices():
    path = str(default_model_file("flame"))
    anny, ref = build("anny", params="flame", model_path=path), build("flame", model_path=path)
    offset = 0.003 * torch.randn(1, anny.num_vertices, 3, generator=torch.Generator().manual_seed(5))
    inputs = random_pose("flame", 2, seed=6)
    expected = ref(**inputs, static_offset=offset).vertices
    torch.testing.assert_close(anny(**inputs, static_offset=offset.reshape(1, -1)).vertices, expected, **TOL)
    # an offset of another mesh (FLAME's 5,023 vertices) says nothing about Anny's: ignored
    torch.testing.assert_close(anny(**inputs, static_offset=torch.ones(1, 5023, 3)).vertices, anny(**inputs).vertices)


@pytest.mark.parametrize("kind", ["flame", "smpl"])
def test_a_file_of_other_vertices_drives_pose_only(kind, tmp_path):
    """A procedural file's shape space is not Anny's: betas change nothing, the joints are
    the groups' Anny bone heads and the pose still moves the body."""
    path = (write_flame if kind == "flame" else write_smpl)(tmp_path / f"{kind}.npz", fmt="npz")
    anny = build("anny", params=kind, model_path=str(path))
    assert anny.shapedirs is None and anny.J_regressor is None
    data = load_model_file(path, anny.num_joints)
    inputs = random_pose(kind, 2, seed=7)
    out = anny(**inputs, betas=torch.randn(2, data["shapedirs"].shape[-1]))
    torch.testing.assert_close(out.vertices, anny(**inputs).vertices)
    assert (out.vertices - anny(transl=inputs["transl"]).vertices).norm(dim=-1).max() > 0.01
    model = anny.model
    heads = model(phenotype_kwargs=torch.full((1, 6), 0.5))["rest_bone_heads"][0] @ anny.frame.T  # [K, 3]
    groups = anny_files.flame_groups(model) if kind == "flame" else anny_files.SMPL_GROUPS
    first = heads[model.bone_labels.index(groups[1][1][0])] - anny.origin  # the second joint's bone head
    torch.testing.assert_close(anny().joints[0, 1], first, **TOL)


def test_auto_resolves_without_a_dataset():
    head = build("anny", topology="head", facial_actions=True)
    assert head.params == "native" and head.num_joints == 64
    with pytest.raises(AvatarkitError, match="params=smpl needs topology=body"):
        build("anny", params="smpl", topology="head")
    with pytest.raises(AvatarkitError, match="params must be one of"):
        build("anny", params="mano")


@pytest.mark.parametrize("topology", ["body", "head"])
def test_native_rest_pose_is_the_template(topology):
    """Zero deltas are the rest pose on both rigs (the body rig's reference orientations
    differ from its rest ones by a few degrees: posing relative to them moved it 1.2 cm)."""
    model = build("anny", params="native", topology=topology)
    torch.testing.assert_close(model().vertices[0], model.v_template, **TOL)
    labels = model.vertex_regions
    assert labels.shape == (model.num_vertices,) and len(labels.unique()) >= 4


def test_anny_caches_under_avatarkits_folder_even_when_imported_first(monkeypatch):
    """``anny.paths`` reads ANNY_CACHE_DIR when first imported: an earlier import used to
    send Anny's ~1 GB cache to ~/.cache/anny."""
    import anny.paths

    monkeypatch.delenv("ANNY_CACHE_DIR", raising=False)
    monkeypatch.setattr(anny.paths, "_ANNY_CACHE_DIR", [anny.paths.DEFAULT_CACHE_PATH])  # as if imported first
    anny_files.configure_cache()
    assert anny.paths.get_anny_cache_path() == cache_dir("anny")
    monkeypatch.setenv("ANNY_CACHE_DIR", str(Path(os.sep, "elsewhere")))  # a user's choice wins
    anny_files.configure_cache()
    assert anny.paths.get_anny_cache_path() == Path(os.sep, "elsewhere")
