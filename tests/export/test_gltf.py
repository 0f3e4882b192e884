"""``format=gltf``: a KHR_gaussian_splatting GLB with the body's skin and the motion.

Read back with an independent parser (``glb_reader``): the splat attributes are the
canonical Gaussians in the extension's conventions, the weights are the deformer's top 4,
the skeleton's rest pose is the canonical pose and its animation the body's joints at
every frame, and the file's own skinning moves the splats where the skinned model puts
them. The Khronos validator reports no errors on any GLB written here.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from avatarkit.avatar.poses import sequence
from avatarkit.avatar.source import open_source
from avatarkit.errors import AvatarkitError
from avatarkit.export.gltf import EXTENSION, avatar_glb, glb_bytes, world_rotation
from avatarkit.export.render import world_up
from avatarkit.export.skin import joint_globals, skinned, top_weights
from avatarkit.rotations import quat_to_rotmat
from glb_reader import Glb, global_matrices, quat_xyzw_to_matrix, skin_points
from npm_packages import validate

#: The validator (its last npm release, 2022) predates the ratified extension, whose
#: attribute semantics ("KHR_gaussian_splatting:ROTATION" ...) it calls invalid names. Those
#: errors, at those attributes only, are the extension's names; anything else fails a test.
EXTENSION_NAME_ERROR = "MESH_PRIMITIVE_INVALID_ATTRIBUTE"


def written(tmp_path: Path, run: Path, method: str, poses: str = "all") -> tuple[Path, object, object]:
    """The GLB of ``run`` with the motion of split ``poses`` (or canonical), its source and export."""
    source = open_source(str(run))
    seq = [] if poses == "canonical" else sequence(source, poses, None)[0]
    glb = avatar_glb(source, seq, 25.0)
    path = tmp_path / f"{method}_{poses}.glb"
    path.write_bytes(glb.data)
    return path, source, glb


def in_gltf_world(glb, points: torch.Tensor) -> np.ndarray:
    """Points of the dataset's world in the GLB's (turned by its ``world`` node). [N, 3]"""
    return points.double().numpy() @ glb.world.T


def renamed_semantics(path: Path) -> Path:
    """A copy whose extension attributes carry application-specific names (``_KHR_…``), which
    the validator accepts and then checks like any other attribute."""
    glb = Glb.read(path)
    attrs = glb.doc["meshes"][0]["primitives"][0]["attributes"]
    for name in [a for a in attrs if a.startswith(EXTENSION + ":")]:
        attrs["_" + name.replace(":", "_")] = attrs.pop(name)
    out = path.with_name(path.stem + "_renamed.glb")
    out.write_bytes(glb_bytes(glb.doc, glb.bin))
    return out


def check_validator(paths: list[Path]) -> None:
    """No error in any file but the extension's attribute names, and none at all once renamed."""
    reports = validate([*paths, *(renamed_semantics(p) for p in paths)])
    for report in reports:
        path, issues = Path(report["path"]), report["issues"]
        errors = [m for m in issues["messages"] if m["severity"] == 0]
        if path.stem.endswith("_renamed"):
            assert not errors, (path.name, errors)
            assert issues["numWarnings"] == 0, (path.name, issues["messages"])
        else:
            unexpected = [m for m in errors if not (m["code"] == EXTENSION_NAME_ERROR
                          and m["pointer"].startswith(f"/meshes/0/primitives/0/attributes/{EXTENSION}:"))]  # fmt: skip
            assert not unexpected, (path.name, unexpected)


@pytest.fixture(scope="module")
def gart_glb(tiny_gart, tmp_path_factory):
    return written(tmp_path_factory.mktemp("gltf_gart"), tiny_gart, "gart")


def test_splat_attributes_follow_the_extension(gart_glb):
    path, source, glb = gart_glb
    f = Glb.read(path)
    prim = f.primitive()
    assert f.doc["extensionsUsed"] == [EXTENSION] and "extensionsRequired" not in f.doc  # opens without it
    assert prim["mode"] == 0 and prim["extensions"][EXTENSION] == {"kernel": "ellipse", "colorSpace": "srgb_rec709_display"}
    g = source.avatar.gaussians
    np.testing.assert_allclose(f.attribute("POSITION"), g["means"].detach().numpy(), atol=1e-7)
    assert f.doc["accessors"][prim["attributes"]["POSITION"]]["min"] == pytest.approx(g["means"].detach().min(0).values.tolist())
    # Quaternions x y z w, unit, the same rotation as the stored w x y z ones.
    q = f.attribute(f"{EXTENSION}:ROTATION").astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-6)
    R = quat_to_rotmat(torch.nn.functional.normalize(g["quats"].detach().double(), dim=-1)).numpy()
    np.testing.assert_allclose(quat_xyzw_to_matrix(q), R, atol=1e-6)
    np.testing.assert_allclose(f.attribute(f"{EXTENSION}:SCALE"), g["scales"].detach().exp().numpy(), rtol=1e-6)
    np.testing.assert_allclose(f.attribute(f"{EXTENSION}:OPACITY"), torch.sigmoid(g["opacities"].detach())[:, 0].numpy(), atol=1e-7)
    # GART's SH live in each Gaussian's frame: at the canonical pose the file holds them
    # turned into world directions, so the colour along any direction is the same.
    degree = source.sh_degree
    sh = np.stack([f.attribute(f"{EXTENSION}:SH_DEGREE_{l}_COEF_{m}") for l in range(degree + 1) for m in range(2 * l + 1)], 1)
    assert f"{EXTENSION}:SH_DEGREE_{degree + 1}_COEF_0" not in prim["attributes"]
    from avatarkit.rasterizers.sh import sh_to_rgb

    d = torch.nn.functional.normalize(torch.randn(len(sh), 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64), dim=-1)
    local = torch.einsum("nij,ni->nj", torch.as_tensor(R), d)  # frameᵀ·d
    stored = torch.cat([g["sh_dc"], g["sh_rest"]], 1).detach().double()
    np.testing.assert_allclose(sh_to_rgb(degree, d, torch.as_tensor(sh, dtype=torch.float64)).numpy(),
                               sh_to_rgb(degree, local, stored).numpy(), atol=2e-5)  # fmt: skip


def test_weights_are_the_deformers_top_four(gart_glb):
    path, source, _ = gart_glb
    f = Glb.read(path)
    joints, weights = f.attribute("JOINTS_0").astype(int), f.attribute("WEIGHTS_0").astype(int)
    assert (weights.sum(1) == 255).all()
    with torch.no_grad():
        W = source.avatar.deformer.weights(source.avatar.gaussians["means"])[:, :24].double().numpy()
    W = np.clip(W, 0, None)
    top = np.sort(W, 1)[:, ::-1][:, :4]
    expect = top / top.sum(1, keepdims=True)
    got = np.take_along_axis(W, joints, 1)
    got = np.where(weights > 0, got / top.sum(1, keepdims=True), 0)
    np.testing.assert_allclose(np.sort(weights / 255.0, 1)[:, ::-1], expect, atol=1 / 255 + 1e-9)  # largest-remainder rounding
    np.testing.assert_allclose(np.sort(got, 1)[:, ::-1], np.where(np.sort(weights, 1)[:, ::-1] > 0, expect, 0), atol=1e-9)


def test_world_rotation_takes_up_to_y():
    for up in ([0, 0, 1], [0, -1, 0], [0.3, 0.2, -0.9], [0, 1, 0]):
        up = np.asarray(up, float) / np.linalg.norm(up)
        R = world_rotation(up)
        np.testing.assert_allclose(R @ up, [0, 1, 0], atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1)


def test_top_weights_round_to_bytes_with_the_exact_sum():
    W = np.random.default_rng(0).dirichlet(np.ones(24) * 0.3, size=500)
    idx, w = top_weights(W)
    assert (w.astype(int).sum(1) == 255).all()
    top = -np.sort(-W, 1)[:, :4]
    np.testing.assert_allclose(w / 255.0, top / top.sum(1, keepdims=True), atol=1 / 255)
    np.testing.assert_array_equal(np.take_along_axis(W, idx.astype(int), 1)[w > 0], top[w > 0])
    assert top_weights(np.zeros((1, 5)))[1].tolist() == [[255, 0, 0, 0]]


def test_skeleton_animation_and_skinning_read_back(gart_glb):
    path, source, glb = gart_glb
    f = Glb.read(path)
    skin = f.doc["skins"][0]
    names = [f.doc["nodes"][j]["name"] for j in skin["joints"]]
    assert names == source.avatar.body.joint_names
    poses, _ = sequence(source, "all", None)
    times = f.accessor(f.doc["animations"][0]["samplers"][0]["input"])
    np.testing.assert_allclose(times, np.arange(len(poses)) / 25.0, atol=1e-7)
    assert f.doc["nodes"][1]["name"] == "world"
    W = global_matrices(f)[1]  # takes the cameras' up direction to glTF's +Y
    np.testing.assert_allclose(W[:3, :3] @ world_up(source.frames("all")), [0, 1, 0], atol=1e-12)
    ibm = f.accessor(skin["inverseBindMatrices"]).astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
    G0 = np.stack(global_matrices(f))[skin["joints"]]
    np.testing.assert_allclose(G0 @ ibm, np.broadcast_to(np.eye(4), G0.shape), atol=2e-5)  # rest = bind: no motion
    for k, pose in enumerate(poses):
        with torch.no_grad():
            truth = joint_globals(source.avatar.body(**pose.args), glb.skin.rest_joints)  # [J, 4, 4]
        G = np.stack(global_matrices(f, k))[skin["joints"]]
        np.testing.assert_allclose(G, W @ truth, atol=2e-5)
        # The file's own skinning puts the splats where the skinned model does.
        np.testing.assert_allclose(skin_points(f, k), in_gltf_world(glb, skinned(glb.skin, glb.motion[k]).means), atol=5e-5)


def test_skinned_model_is_the_deformer_at_the_canonical_pose_and_close_when_posed(gart_glb):
    """At the bind pose the skin is the identity; posed, the top-4 8-bit skin follows the
    deformer's own blend (GART's latent bones and full weights) to within a few millimetres."""
    _, source, glb = gart_glb
    poses, _ = sequence(source, "all", None)
    with torch.no_grad():
        full = source.posed(poses[-1])[1].means.numpy()
    ours = skinned(glb.skin, glb.motion[-1]).means.numpy()
    assert np.median(np.linalg.norm(full - ours, axis=1)) < 5e-3
    rest = skinned(glb.skin, glb.skin.bind)
    np.testing.assert_allclose(rest.means.numpy(), glb.skin.gaussians.means.numpy(), atol=1e-5)


def test_head_skin_follows_flame_joints(tiny_run, tmp_path):
    path, source, glb = written(tmp_path, tiny_run, "head")
    f = Glb.read(path)
    assert [f.doc["nodes"][j]["name"] for j in f.doc["skins"][0]["joints"]] == source.avatar.body.joint_names
    g = source.avatar.gaussians
    faces = source.avatar.body.faces[g["binding"]]
    W = source.avatar.body.lbs_weights[faces].mean(1).double().numpy()  # the offset binding: the face's centroid
    joints, weights = f.attribute("JOINTS_0").astype(int), f.attribute("WEIGHTS_0").astype(int)
    top = -np.sort(-W, 1)[:, :4]
    np.testing.assert_allclose(-np.sort(-weights / 255.0, 1), top / top.sum(1, keepdims=True), atol=1 / 255 + 1e-9)  # largest-remainder rounding
    # Canonical splats: the deformer's output at the rest pose with the subject's shape.
    with torch.no_grad():
        from avatarkit.avatar.poses import canonical_pose

        rest = source.posed(canonical_pose(source))[1]
    np.testing.assert_allclose(f.attribute("POSITION"), rest.means.numpy(), atol=1e-6)
    poses, _ = sequence(source, "all", None)
    assert abs(glb.world[0, 0] - 1) > 1e-6  # this subject's cameras are not +Y up: the world node turns them
    for k in range(len(poses)):
        np.testing.assert_allclose(skin_points(f, k), in_gltf_world(glb, skinned(glb.skin, glb.motion[k]).means), atol=5e-5)


def test_every_written_glb_validates(gart_glb, tiny_run, tiny_body, tmp_path):
    paths = [gart_glb[0],
             written(tmp_path, tiny_run, "head")[0],
             written(tmp_path, tiny_run, "head", "canonical")[0],
             written(tmp_path, tiny_body("gauhuman"), "gauhuman", "test")[0]]  # fmt: skip
    check_validator(paths)


def test_export_command_writes_a_glb_and_a_player_of_a_pose_file(tiny_gart, tmp_path):
    source = open_source(str(tiny_gart))
    rows = [source.params[t] for t in source.timesteps("all")]
    np.savez(tmp_path / "walk.npz", **{k: np.stack([r[k] for r in rows]) for k in ("global_orient", "body_pose", "transl")})
    proc = subprocess.run([sys.executable, "-m", "avatarkit", "export", f"run={tiny_gart}", "format=[gltf,web]",
                           f"pose_file={tmp_path / 'walk.npz'}", "fps=10", f"out={tmp_path / 'walk'}"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "latent bones" in proc.stdout  # says what the skin leaves out
    f = Glb.read(tmp_path / "walk.glb")
    times = f.accessor(f.doc["animations"][0]["samplers"][0]["input"])
    np.testing.assert_allclose(times, np.arange(len(rows)) / 10.0, atol=1e-7)
    assert f.doc["asset"]["extras"]["frames"][0] == "walk_00000"
    check_validator([tmp_path / "walk.glb"])
    # The player folder: the same GLB, and the pinned JavaScript from the CDN by default.
    web = tmp_path / "walk_web"
    assert sorted(p.name for p in web.iterdir()) == ["gart_synth_body_walk.glb", "index.html", "player.js"]
    assert (web / "gart_synth_body_walk.glb").read_bytes() == (tmp_path / "walk.glb").read_bytes()
    html = (web / "index.html").read_text()
    importmap = json.loads(html.split('<script type="importmap">', 1)[1].split("</script>", 1)[0])
    assert importmap["imports"]["@sparkjsdev/spark"] == "https://cdn.jsdelivr.net/npm/@sparkjsdev/spark@2.4.0/dist/spark.module.js"
    assert importmap["imports"]["three"] == "https://cdn.jsdelivr.net/npm/three@0.180.0/build/three.module.js"
    with pytest.raises(AvatarkitError, match="fps must be > 0"):
        avatar_glb(source, [], 0.0)


def test_a_deformer_without_joints_is_refused(gart_glb, monkeypatch):
    _, source, _ = gart_glb
    monkeypatch.setitem(source.cfg, "deformer", {**source.cfg["deformer"], "name": "tet_cage"})
    with pytest.raises(AvatarkitError, match="format=gltf skins the deformers .* 'tet_cage'"):
        avatar_glb(source, [], 25.0)
