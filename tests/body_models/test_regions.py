"""Per-vertex region labels: loaded from model files, kept through teeth, voted on the cage."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from avatarkit.body_models import build
from avatarkit.body_models.regions import REGIONS, REGIONS_KEY
from avatarkit.errors import AvatarkitError


@pytest.mark.parametrize("kind", ["flame", "smpl"])
def test_labels_are_the_files(kind, flame_files, smpl_files):
    for fmt, path in (flame_files if kind == "flame" else smpl_files).items():
        model = build(kind, model_path=str(path))
        expected = np.load(flame_files["npz"] if kind == "flame" else smpl_files["npz"])[REGIONS_KEY]
        assert model.vertex_regions.dtype == torch.long, fmt
        assert np.array_equal(model.vertex_regions.numpy(), expected), fmt


def test_official_files_have_none(flame_files, tmp_path):
    data = dict(np.load(flame_files["npz"]))
    del data[REGIONS_KEY]
    np.savez(tmp_path / "generic_model.npz", **data)
    assert build("flame", model_path=str(tmp_path / "generic_model.npz")).vertex_regions is None


@pytest.mark.parametrize("bad", [np.zeros(7, np.int32), np.full(5, 0.5), "wrong-range"])
def test_bad_labels_name_file_and_key(flame_files, tmp_path, bad):
    data = dict(np.load(flame_files["npz"]))
    V = len(data["v_template"])
    if isinstance(bad, str):  # labels outside REGIONS
        bad = np.full(V, 99, np.int32)
    data[REGIONS_KEY] = np.resize(bad, V) if bad.dtype.kind == "f" else bad
    path = tmp_path / "generic_model.npz"
    np.savez(path, **data)
    with pytest.raises(AvatarkitError, match=rf"{path}: key '{REGIONS_KEY}'"):
        build("flame", model_path=str(path))


def test_teeth_are_labelled_teeth(flame_files):
    plain = build("flame", model_path=str(flame_files["npz"]))
    toothed = build("flame", model_path=str(flame_files["npz"]), teeth=True)
    assert torch.equal(toothed.vertex_regions[: plain.num_vertices], plain.vertex_regions)
    assert (toothed.vertex_regions[plain.num_vertices :] == REGIONS["teeth"]).all()


def test_cage_labels_are_each_clusters_majority(flame_files):
    cage = build("cage", source="flame", model_path=str(flame_files["npz"]), num_vertices=300)
    source, ids = cage.source.vertex_regions.numpy(), cage.cluster_ids.numpy()
    labels = cage.vertex_regions.numpy()
    assert labels.shape == (cage.num_vertices,)
    for c in range(cage.num_vertices):
        counts = np.bincount(source[ids == c], minlength=len(REGIONS))
        assert counts[labels[c]] == counts.max(), c
    assert {REGIONS["hair"], REGIONS["skin"]} <= set(labels.tolist())


def test_cage_of_an_unlabelled_source_has_none(flame_files, tmp_path):
    data = dict(np.load(flame_files["npz"]))
    del data[REGIONS_KEY]
    np.savez(tmp_path / "generic_model.npz", **data)
    assert build("cage", source="flame", model_path=str(tmp_path / "generic_model.npz")).vertex_regions is None
