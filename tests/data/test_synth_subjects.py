"""Synthetic subjects: written in the nersemble layout, read back by the same loader."""

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from avatarkit.body_models import build
from avatarkit.data import DATASETS
from avatarkit.data.synth import format as synth_format
from avatarkit.data.synth import make_subject, motion
from avatarkit.data.synth.mesh_raster import project

TINY = dict(kind="head", seed=3, resolution=32, n_cameras=3, n_frames=4, variant="procedural")


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    return make_subject(tmp_path_factory.mktemp("synth") / "head", **TINY)


@pytest.fixture(scope="module")
def body(tmp_path_factory):
    return make_subject(tmp_path_factory.mktemp("synth") / "body", **{**TINY, "kind": "body"})


@pytest.fixture(params=["head", "body"])
def any_subject(request):
    return request.getfixturevalue("subject" if request.param == "head" else "body")


def _load(root):
    return DATASETS.build({"name": "nersemble", "root": str(root)})


def _model(ds):
    return build(ds.body_kind, model_path=str(ds.body_model_path))


def _posed_vertices(ds, t):
    model = _model(ds)
    args = {k: torch.from_numpy(v)[None] for k, v in ds.body_params(t).items()}
    with torch.no_grad():
        return model(**args).vertices[0].double().numpy()


def test_split_sizes(any_subject):
    ds = _load(any_subject)
    # 3 cameras: the middle one is held out; 4 frames: the last one is held out.
    assert [len(ds.frames(s)) for s in ("train", "val", "test")] == [6, 3, 3]
    assert ds.timesteps("train") == ds.timesteps("val") == [0, 1, 2] and ds.timesteps("test") == [3]
    assert {f.camera for f in ds.frames("val")} == {1}
    model = "flame" if any_subject.name == "head" else "smpl"
    assert ds.body_kind == model and ds.body_model_path == any_subject / "body_model" / f"{model}.npz"
    ds.validate()


def test_vertices_project_where_the_mesh_was_drawn(any_subject):
    ds = _load(any_subject)
    for f in ds.frames("train") + ds.frames("test"):
        px, z = project(_posed_vertices(ds, f.timestep), f.K, f.w2c)
        assert (z > 0).all()
        _, mask = ds.load(f)
        # Every vertex lies inside the silhouette, and the silhouette spans the vertices.
        drawn = cv2.dilate((mask > 0).astype(np.uint8), np.ones((3, 3), np.uint8))
        col, row = np.clip(px.astype(int), 0, f.width - 1).T
        assert drawn[row, col].all()
        rows, cols = np.nonzero(mask > 0)
        np.testing.assert_allclose([cols.min(), rows.min()], np.floor(px.min(0)), atol=1)
        np.testing.assert_allclose([cols.max(), rows.max()], np.floor(px.max(0)), atol=1)


def test_body_params_read_back_as_written(any_subject):
    ds = _load(any_subject)
    model = _model(ds)
    if ds.body_kind == "flame":
        written = motion.head_sequence(4, model.num_betas, model.num_expression, TINY["seed"])
    else:
        with torch.no_grad():
            rest_joints = model().joints[0, :24].double().numpy()
        written = motion.body_sequence(4, model.num_betas, TINY["seed"], rest_joints)
    for t in range(4):
        got = ds.body_params(t)
        assert set(got) == set(written)
        for key, value in written.items():
            np.testing.assert_array_equal(got[key], value[t].astype(np.float32), err_msg=key)


def test_same_seed_same_files_other_seed_other_images(subject, tmp_path):
    again = make_subject(tmp_path / "again", **TINY)
    for name in ("transforms_train.json", "transforms_test.json", "images/00001_02.png", "fg_masks/00003_01.png"):
        assert (again / name).read_bytes() == (subject / name).read_bytes(), name
    other = make_subject(tmp_path / "other", **{**TINY, "seed": 4, "n_frames": 1})
    a = cv2.imread(str(subject / "images/00000_00.png"), cv2.IMREAD_UNCHANGED)
    b = cv2.imread(str(other / "images/00000_00.png"), cv2.IMREAD_UNCHANGED)
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 2


def test_images_have_detail_and_a_soft_edge(any_subject):
    ds = _load(any_subject)
    rgb, mask = ds.load(ds.frames("train")[0])
    inside = mask > 0.999
    assert inside.sum() > 30 and ((mask > 0) & (mask < 1)).sum() > 10
    assert rgb[inside].std(0).mean() > 0.03  # not a flat colour
    np.testing.assert_allclose(rgb[mask == 0], 1.0)  # white background


def test_synth_format_generates_once_then_reuses_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("AVATARKIT_CACHE", str(tmp_path / "cache"))
    cfg = {"name": "synth", **{**TINY, "n_frames": 2, "n_cameras": 2, "resolution": 16}}
    first = DATASETS.build(cfg)
    assert len(first.frames("train")) == 1 and first.root.parent == tmp_path / "cache" / "subjects"
    assert first.root.name.startswith("head-") and json.loads((first.root / "synth.json").read_text())["seed"] == 3

    def refuse(*args, **kwargs):
        raise AssertionError("regenerated a cached subject")

    monkeypatch.setattr(synth_format, "make_subject", refuse)
    second = DATASETS.build(cfg)
    assert second.root == first.root
    assert [p.name for p in first.root.parent.iterdir()] == [first.root.name]  # no temp folders left
    with pytest.raises(AssertionError):
        DATASETS.build({**cfg, "seed": 5})


def test_copy_of_subject_is_independent_of_its_folder(subject, tmp_path):
    moved = shutil.copytree(subject, tmp_path / "moved")
    ds = _load(moved)
    assert all(str(f.image_path).startswith(str(moved)) for f in ds.frames("train"))


def test_train_cameras_restrict_the_train_split_only(tmp_path, monkeypatch):
    monkeypatch.setenv("AVATARKIT_CACHE", str(tmp_path / "cache"))
    cfg = {"name": "synth", **{**TINY, "kind": "body", "n_cameras": 12, "n_frames": 2, "resolution": 16}}
    full = DATASETS.build(cfg)
    sparse = DATASETS.build({**cfg, "train_cameras": [0, 3, 6, 9]})
    assert sparse.root == full.root  # the same cached subject, read with fewer training views
    assert sorted({f.camera for f in sparse.frames("train")}) == [0, 3, 6, 9]
    assert len(sparse.frames("train")) == 4 * len(sparse.timesteps("train"))
    for split in ("val", "test"):
        assert [(f.camera, f.timestep) for f in sparse.frames(split)] == [(f.camera, f.timestep) for f in full.frames(split)]
    held = sorted({f.camera for f in full.frames("val")})
    with pytest.raises(Exception, match=rf"data.train_cameras: no training camera \[{held[0]}\]"):
        DATASETS.build({**cfg, "train_cameras": [held[0]]})
    with pytest.raises(Exception, match="data.train_cameras must be a list of camera indices"):
        DATASETS.build({**cfg, "train_cameras": "0,3"})
