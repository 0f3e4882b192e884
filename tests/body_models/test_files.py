"""Generated model files have the official layout, regions, and optional teeth."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse
import torch

from avatarkit.body_models import build
from avatarkit.body_models.files import write_flame, write_smpl
from avatarkit.safe_io.pickles import load_pickle
from avatarkit.body_models.regions import REGIONS, REGIONS_KEY
from avatarkit.errors import AvatarkitError

LAYOUT = {  # key: (dtype, shape with V vertices, F faces)
    "flame": {"v_template": ("f8", ("V", 3)), "f": ("u4", ("F", 3)), "shapedirs": ("f8", ("V", 3, 400)),
              "posedirs": ("f8", ("V", 3, 36)), "J_regressor": ("f8", (5, "V")), "J": ("f8", (5, 3)),
              "weights": ("f8", ("V", 5)), "kintree_table": ("i8", (2, 5))},
    "smpl": {"v_template": ("f8", ("V", 3)), "f": ("u4", ("F", 3)), "shapedirs": ("f8", ("V", 3, 10)),
             "posedirs": ("f8", ("V", 3, 207)), "J_regressor": ("f8", (24, "V")), "J": ("f8", (24, 3)),
             "weights": ("f8", ("V", 24)), "kintree_table": ("i8", (2, 24))},
}  # fmt: skip


@pytest.mark.parametrize("kind", ["flame", "smpl"])
@pytest.mark.parametrize("fmt", ["pkl", "npz"])
def test_official_layout(kind, fmt, flame_files, smpl_files):
    path = (flame_files if kind == "flame" else smpl_files)[fmt]
    data = load_pickle(path) if fmt == "pkl" else dict(np.load(path))
    sizes = {"V": data["v_template"].shape[0], "F": data["f"].shape[0]}
    for key, (dtype, shape) in LAYOUT[kind].items():
        value = data[key]
        if key == "J_regressor" and fmt == "pkl":
            assert isinstance(value, scipy.sparse.csc_matrix)
        assert value.dtype == np.dtype(dtype), key
        assert value.shape == tuple(sizes.get(s, s) for s in shape), key
    assert data["kintree_table"][0, 0] == 4294967295
    assert str(data["bs_style"]) == "lbs" and str(data["bs_type"]) == "lrotmin"
    labels = data[REGIONS_KEY]
    assert labels.shape == (sizes["V"],) and set(np.unique(labels)) <= set(REGIONS.values())


def test_procedural_head_is_a_head(flame_files):
    flame = build("flame", model_path=str(flame_files["npz"]))
    labels = np.load(flame_files["npz"])[REGIONS_KEY]
    assert 2000 <= flame.num_vertices <= 5000
    for region in ("skin", "hair", "eyes", "lips", "eyebrows"):
        assert (labels == REGIONS[region]).any(), region
    closed, opened = flame(), flame(jaw_pose=torch.tensor([[0.35, 0.0, 0.0]]))
    moved = (opened.vertices - closed.vertices).norm(dim=-1)[0]
    lips = torch.as_tensor(labels == REGIONS["lips"])
    assert moved[lips].max() > 0.01, "the jaw opens the mouth"
    eyes = torch.as_tensor(labels == REGIONS["eyes"])
    gaze = flame(leye_pose=torch.tensor([[0.0, 0.4, 0.0]])).vertices
    turned = (gaze - closed.vertices).norm(dim=-1)[0] > 1e-4
    left_eye = eyes & (closed.vertices[0, :, 0] > 0)
    assert not (turned & ~left_eye).any() and turned[left_eye].float().mean() > 0.8  # poles stay on the axis


def test_teeth(flame_files):
    plain = build("flame", model_path=str(flame_files["npz"]))
    teeth = build("flame", model_path=str(flame_files["npz"]), teeth=True)
    V, n = plain.num_vertices, teeth.num_vertices - plain.num_vertices
    assert n > 0 and teeth.faces.max() == teeth.num_vertices - 1
    weights = teeth.lbs_weights[V:]
    upper, lower = weights[:, 1] == 1, weights[:, 2] == 1
    assert (upper | lower).all() and upper.sum() == lower.sum()
    jaw = torch.tensor([[0.3, 0.0, 0.0]])
    rest, opened = teeth(), teeth(jaw_pose=jaw)
    torch.testing.assert_close(opened.vertices[0, :V], plain(jaw_pose=jaw).vertices[0])
    moved = (opened.vertices - rest.vertices)[0, V:].norm(dim=-1)
    assert moved[lower].min() > 1e-3 and moved[upper].max() < 1e-6


def test_npz_has_no_pickled_objects(smpl_files):
    with np.load(smpl_files["npz"], allow_pickle=False) as data:
        assert all(data[k].dtype != object for k in data.files)


def test_bad_writer_arguments(tmp_path):
    with pytest.raises(AvatarkitError, match="variant"):
        write_flame(tmp_path / "x.pkl", variant="nope")
    with pytest.raises(AvatarkitError, match=r"must end in \.npz"):
        write_smpl(tmp_path / "x.pkl", fmt="npz")


def test_child_build_reports_its_error(tmp_path):
    """The Anny-derived default files are built in a child process; its failure reaches
    the caller as the child's own message, and nothing is left at the path."""
    from avatarkit.body_models.files import build_in_child

    with pytest.raises(AvatarkitError, match=r"from Anny failed: usage: python -m avatarkit.body_models.files"):
        build_in_child("head", tmp_path / "head.pkl")
    assert not any(tmp_path.iterdir())
