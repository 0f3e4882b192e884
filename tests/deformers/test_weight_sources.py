"""LBS weight sources as components: one registry entry and config each, chosen by
``deformer.weights``; configs saved with the earlier flat keys still build."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from avatarkit.body_models import build as build_body
from avatarkit.body_models.files import write_smpl
from avatarkit.deformers import DEFORMERS
from avatarkit.deformers import skinning_weights as sw
from avatarkit.deformers.lbs import LBS
from avatarkit.errors import AvatarkitError


@pytest.fixture(scope="module")
def body(tmp_path_factory):
    path = write_smpl(tmp_path_factory.mktemp("smpl") / "SMPL_NEUTRAL.npz", fmt="npz")
    return build_body("smpl", model_path=str(path))


def test_every_source_is_registered_with_a_config_of_its_own():
    assert sw.WEIGHT_SOURCES.names() == ["nearest", "triplane", "voxel"]
    lbs_keys = {f.name for f in dataclasses.fields(LBS.Config)}
    for name in sw.WEIGHT_SOURCES.names():
        fields = {f.name for f in dataclasses.fields(sw.WEIGHT_SOURCES.get(name).Config)}
        assert fields and not fields & lbs_keys, name  # no source setting is a deformer key


def test_a_name_alone_is_the_source_with_its_defaults(body):
    deformer = DEFORMERS.build({"name": "lbs", "weights": "triplane"}, body=body)
    assert deformer.source_cls is sw.TriplaneWeights and deformer.source_cfg == sw.TriplaneWeights.Config()


@pytest.mark.parametrize("weights,message", [
    ("foo", "unknown weight_source 'foo'; registered: nearest, triplane, voxel"),
    ({"name": "nearest", "resolution": 8},
     r"weight_source 'nearest': unknown key\(s\) \['resolution'\]; accepted: \['offsets'\]"),
    ({"resolution": 8}, "weight_source config has no 'name'"),
    (3, "deformer.weights must be a weight source's name or settings, got 3"),
])  # fmt: skip
def test_bad_weight_settings_fail_in_one_line(body, weights, message):
    with pytest.raises(AvatarkitError, match=message):
        DEFORMERS.build({"name": "lbs", "weights": weights}, body=body)


def test_a_config_with_the_flat_keys_of_an_earlier_version_is_migrated(body):
    old = {"name": "pose_residual", "weights": "voxel", "voxel_resolution": 16, "voxel_smoothing": 2, "voxel_tv": 0.3,
           "voxel_correction": 0.2, "latent_bones": 2, "weight_offsets": False, "triplane_channels": 32,
           "canonical_pose": "da", "residual_width": 8}  # fmt: skip
    deformer = DEFORMERS.build(old, body=body)
    assert deformer.source_cls is sw.VoxelWeights
    assert deformer.source_cfg == sw.VoxelWeights.Config(resolution=16, smoothing=2, tv=0.3, magnitude=0.2,
                                                         latent_bones=2)  # fmt: skip
    assert deformer.cfg.canonical_pose == "da" and deformer.cfg.residual_width == 8
    deformer.prepare({"betas": torch.zeros(1, 10)})
    # the learned parameters keep the names that lr groups and checkpoints use
    names = {n for n, _ in deformer.named_parameters()}
    assert {"weight_source.correction", "weight_source.extra"} <= names
    assert any(n.startswith("latent.") for n in names)


def test_flat_keys_beside_a_weights_mapping_are_refused(body):
    with pytest.raises(AvatarkitError, match=r"\['voxel_resolution'\] moved under deformer.weights"):
        DEFORMERS.build({"name": "lbs", "weights": {"name": "voxel"}, "voxel_resolution": 16}, body=body)


def test_gauhuman_weights_are_the_nearest_vertex_weights_corrected_in_log_space():
    """GauHuman's correction: softmax(log(w_nearest + 1e-9) + offset(encoding(x))); on weights
    that are zero on most joints the 1e-9 decides how little the offset can give them."""
    g = torch.Generator().manual_seed(0)
    vertices = torch.rand(50, 3, generator=g)
    weights = torch.nn.functional.one_hot(torch.randint(6, (50,), generator=g), 6).float()  # [V, J] one-hot
    source = sw.NearestWeights(sw.NearestWeights.Config(offsets=True), vertices, weights)
    with torch.no_grad():  # an offset of order one (the default init's is tiny, a deep random one saturates)
        torch.nn.init.normal_(source.offsets.out.weight, std=0.02, generator=g)
        torch.nn.init.normal_(source.offsets.out.bias, std=1.0, generator=g)
    x = torch.rand(20, 3, generator=g)
    nearest = torch.cdist(x, vertices).argmin(1)  # brute force, independent of the k-d tree
    with torch.no_grad():
        delta = source.offsets(sw.positional_encoding(x, sw.NearestWeights.freqs))
        expected = torch.softmax(torch.log(weights[nearest] + 1e-9) + delta, -1)
        torch.testing.assert_close(source(x), expected, rtol=0, atol=1e-6)
