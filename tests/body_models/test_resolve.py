"""A run's body_model config is made concrete for its dataset (``resolve_body_config``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import pytest

from avatarkit.body_models import build, resolve_body_config
from avatarkit.errors import AvatarkitError


@dataclass
class Data:
    body_kind: str
    body_model_path: Optional[Path]


def test_file_models_take_the_datasets_file(flame_files):
    data = Data("flame", flame_files["npz"])
    assert resolve_body_config({"name": "flame", "model_path": None}, data)["model_path"] == str(flame_files["npz"])
    assert resolve_body_config({"name": "flame", "model_path": "mine.pkl"}, data)["model_path"] == "mine.pkl"
    with pytest.raises(AvatarkitError, match="body_model 'smpl' needs body_model.model_path"):
        resolve_body_config({"name": "smpl", "model_path": None}, Data("smpl", None))


@pytest.mark.parametrize("kind", ["flame", "smpl"])
def test_auto_is_the_datasets_kind(kind, flame_files, smpl_files):
    path = (flame_files if kind == "flame" else smpl_files)["npz"]
    data = Data(kind, path)
    auto = resolve_body_config({"name": "auto", "model_path": None}, data)
    assert auto == {"name": kind, "model_path": str(path)}
    assert build(**auto).registry_name == kind
    cage = {"name": "cage", "source": "auto", "model_path": None, "num_vertices": 64, "source_options": {}}
    cage = resolve_body_config(cage, data)
    assert cage["source"] == kind and cage["model_path"] == str(path)
    assert build(**cage).source.registry_name == kind
    anny = resolve_body_config({"name": "anny", "params": "auto", "topology": "auto", "model_path": None}, data)
    assert anny["params"] == kind and anny["model_path"] == str(path)
    # what is named stays: a cage of Anny gets Anny's own resolution
    cage_of_anny = resolve_body_config({"name": "cage", "source": "anny", "model_path": None, "source_options": {}}, data)
    assert cage_of_anny["source"] == "anny" and cage_of_anny["source_options"]["params"] == kind


def test_anny_needs_no_file():
    assert resolve_body_config({"name": "anny", "model_path": None}, Data("smpl", None))["params"] == "smpl"


def test_unresolved_cage_says_what_to_do(flame_files):
    with pytest.raises(AvatarkitError, match="source 'auto' is the dataset's body model"):
        build("cage", model_path=str(flame_files["npz"]))
    with pytest.raises(AvatarkitError, match="other than 'cage'"):
        resolve_body_config({"name": "cage", "source": "cage"}, Data("flame", flame_files["npz"]))
