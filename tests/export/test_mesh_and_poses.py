"""The posed mesh files, and the three pose sources: a split's timestep, a pose file, the rest pose."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
import trimesh

from avatarkit.errors import AvatarkitError
from avatarkit.export.mesh import write_mesh
from avatarkit.avatar.poses import canonical_pose, dataset_pose, read_pose_file, select_pose
from avatarkit.avatar.source import open_source


@pytest.fixture(scope="module")
def source(tiny_run):
    return open_source(str(tiny_run))


def loaded_vertices(path):
    mesh = trimesh.load(str(path), process=False, force="mesh")
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


@pytest.mark.parametrize("kind", ["obj", "ply", "glb"])
def test_mesh_files_hold_the_posed_body(source, tmp_path, kind):
    body_out, _ = source.posed(dataset_pose(source, "test", None))
    verts, faces = body_out.vertices[0].numpy(), source.avatar.body.faces.numpy()
    write_mesh(tmp_path / f"m.{kind}", verts, faces)
    got_v, got_f = loaded_vertices(tmp_path / f"m.{kind}")
    np.testing.assert_allclose(got_v, verts, atol=1e-6)
    np.testing.assert_array_equal(got_f, faces)


def test_a_pose_file_poses_like_the_dataset(source, tmp_path):
    steps = source.timesteps("all")[:2]
    rows = [source.params[t] for t in steps]
    arrays = {k: np.stack([r[k] for r in rows]) for k in rows[0] if k != "betas"}
    np.savez(tmp_path / "motion.npz", **arrays, betas=np.zeros_like(rows[0]["betas"]) + 3.0)
    poses, notes = read_pose_file(tmp_path / "motion.npz", source)
    assert len(poses) == 2 and any("betas" in n for n in notes)  # its shape is ignored, with a note
    for pose, t in zip(poses, steps):
        _, a = source.posed(pose)
        _, b = source.posed(dataset_pose(source, "all", t))
        assert torch.equal(a.means, b.means) and torch.equal(a.quats, b.quats)
    picked, _ = select_pose(source, "test", None, str(tmp_path / "motion.npz"), 1, False)
    assert picked.label == "motion_00001"


def test_the_canonical_pose_is_the_rest_body(source):
    body_out, gs = source.posed(canonical_pose(source))
    rest = source.avatar.body(betas=torch.as_tensor(source.shape()["betas"], dtype=torch.float32)[None])
    torch.testing.assert_close(body_out.vertices, rest.vertices)
    assert torch.isfinite(gs.means).all()


def test_bad_pose_files_are_named(source, tmp_path):
    np.savez(tmp_path / "typo.npz", jaw_pos=np.zeros((2, 3)))
    with pytest.raises(AvatarkitError, match=r"typo.npz: unknown key\(s\) \['jaw_pos'\]"):
        read_pose_file(tmp_path / "typo.npz", source)
    np.savez(tmp_path / "short.npz", jaw_pose=np.zeros((2, 3)), expression=np.zeros((3, 100)))
    with pytest.raises(AvatarkitError, match="disagree on the number of frames"):
        read_pose_file(tmp_path / "short.npz", source)
    np.savez(tmp_path / "wide.npz", jaw_pose=np.zeros((2, 7)))
    with pytest.raises(AvatarkitError, match="wide.npz: 'jaw_pose' must be"):
        read_pose_file(tmp_path / "wide.npz", source)


def test_export_command_writes_every_format(tiny_run, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "avatarkit", "export", f"run={tiny_run}", "format=[ply,splat,mesh,avatar]",
                           "mesh_format=glb", "canonical=true", f"out={tmp_path / 'rest'}"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    for name in ("rest.ply", "rest.splat", "rest_mesh.glb", "rest.avatar"):
        assert (tmp_path / name).stat().st_size > 0, name
    n = len(open_source(str(tiny_run)).avatar.gaussians)
    assert (tmp_path / "rest.splat").stat().st_size == 32 * n
    bad = subprocess.run([sys.executable, "-m", "avatarkit", "export", f"run={tiny_run}", "format=usdz"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=600)  # fmt: skip
    assert bad.returncode == 2 and "format must be one of" in bad.stderr and "Traceback" not in bad.stderr
