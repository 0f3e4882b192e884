"""Each setting has one default: the dataclasses are the defaults, YAML files hold only what
differs from what they compose (docs/configuration.md)."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

import pytest
import yaml
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from avatarkit import registry
from avatarkit.conf import store
from avatarkit.data.perturbation import NOISE_KEYS
from avatarkit.deformers import DEFORMERS
from avatarkit.deformers import skinning_weights as sw

CONF = Path(store.__file__).resolve().parent
#: Folders whose files compose a node and state what differs, and how to select each file.
PRESET_DIRS = {"method": "method", "deformer": "deformer", "densifier": "densifier", "debug": "debug", "data": "data",
               "protocol": "protocol"}
#: The command config a preset folder belongs to, where it is not `train`.
PRIMARY = {"protocol": "eval"}


def preset_files() -> list[Path]:
    return sorted(p for d in PRESET_DIRS for p in (CONF / d).rglob("*.yaml"))


def composed(conf_dir: Path, overrides: list[str], primary: str | None = "train") -> dict[str, Any]:
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(conf_dir), version_base="1.3"):
        cfg = compose(primary, overrides=overrides)
    return OmegaConf.to_container(cfg, resolve=False)


def selection(path: Path) -> tuple[list[str], list[str]]:
    """The override that selects a preset file and the package its keys land in."""
    rel = path.relative_to(CONF).with_suffix("")
    group, option = rel.parts[0], "/".join(rel.parts[1:])
    text = path.read_text()
    package = [] if "@package _global_" in text else [group]
    return [f"{group}={option}"], package


def leaves(d: Any, prefix: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Any]]:
    """(path, value) of every leaf; an empty mapping or any list is a leaf."""
    if isinstance(d, dict) and d:
        return [leaf for k, v in d.items() for leaf in leaves(v, (*prefix, k))]
    return [(prefix, d)]


def lookup(d: Any, path: tuple[str, ...]) -> Any:
    for key in path:
        if not isinstance(d, dict) or key not in d:
            return "<absent>"
        d = d[key]
    return d


@pytest.mark.parametrize("path", preset_files(), ids=lambda p: str(p.relative_to(CONF)))
def test_a_preset_sets_no_key_to_the_value_it_would_inherit(path, tmp_path):
    own = yaml.safe_load(path.read_text()) or {}
    defaults = own.pop("defaults", None)
    copy = tmp_path / "conf"
    shutil.copytree(CONF, copy, ignore=shutil.ignore_patterns("*.py", "__pycache__"))
    header = "# @package _global_\n" if "@package _global_" in path.read_text() else ""
    stripped = yaml.safe_dump({"defaults": defaults} if defaults else {})
    (copy / path.relative_to(CONF)).write_text(header + stripped)
    overrides, package = selection(path)
    inherited = composed(copy, overrides, PRIMARY.get(package[0] if package else "", "train"))
    for prefix in package:
        inherited = inherited[prefix]
    if "lr" in inherited:  # a deformer's networks' rates default to its class's learning_rates
        deformer = DEFORMERS.get(inherited["deformer"]["name"])
        inherited["lr"]["extra"] = {**deformer.learning_rates, **inherited["lr"]["extra"]}
    # OmegaConf's YAML reading (5.0e5 is a float), as Hydra reads the file
    own = OmegaConf.to_container(OmegaConf.create(own))
    same = [".".join(p) for p, v in leaves(own) if lookup(inherited, p) == v and type(lookup(inherited, p)) is type(v)]
    assert not same, f"{path.relative_to(CONF)} restates inherited value(s) of {same}"


def component_nodes() -> list[tuple[str, str]]:
    registry.load_all()
    return [(group, name) for kind, group in store.GROUPS.items() for name in registry.ALL[kind].names()]


@pytest.mark.parametrize(("group", "name"), component_nodes(), ids=lambda x: str(x))
def test_a_bare_component_composes_to_its_dataclass_defaults(group, name):
    kind = {g: k for k, g in store.GROUPS.items()}[group]
    cls = registry.ALL[kind].get(name)
    expected = {"name": name, **store.defaults(cls.Config)}
    if group == "deformer/weights":
        cfg = composed(CONF, ["+deformer=lbs", f"deformer/weights={name}"], None)["deformer"]["weights"]
    else:
        cfg = composed(CONF, [f"+{group}={name}"], None)[group]
    if group == "dataset":  # every format's node carries the perturbation settings
        expected |= {key: store.defaults(noise) for key, noise in NOISE_KEYS.items()}
    if "weights" in expected:  # the weight source's own node, with its defaults
        source = sw.WEIGHT_SOURCES.get(expected["weights"])
        expected["weights"] = {"name": expected["weights"], **store.defaults(source.Config)}
    assert cfg == expected


def test_the_run_settings_compose_to_their_dataclass_defaults():
    cfg = composed(CONF, ["~method", "~data"])
    for section, cls in store.settings_classes().items():
        assert cfg[section] == store.defaults(cls), section


@pytest.mark.parametrize("group", ["deformer", "densifier", "rasterizer", "body_model"])
def test_no_component_yaml_copies_a_dataclass(group):
    """A YAML file of a component group composes a node (its defaults list) instead of
    restating one: so a dataclass default and a YAML default can never disagree."""
    for path in sorted((CONF / group).glob("*.yaml")):
        text = yaml.safe_load(path.read_text()) or {}
        if text.get("name") == "auto":  # the dataset's own body model: no dataclass
            continue
        assert text.get("defaults"), f"{path.relative_to(CONF)} composes no node"


def test_an_entry_extending_another_composes_it():
    from avatarkit.deformers import DEFORMERS
    from avatarkit.densifiers import DENSIFIERS

    assert store.parent_entry(DEFORMERS, DEFORMERS.get("pose_residual"))[0] == "lbs"
    assert store.parent_entry(DEFORMERS, DEFORMERS.get("tet_cage"))[0] == "lbs"
    assert store.parent_entry(DENSIFIERS, DENSIFIERS.get("binding_aware"))[0] == "adc"
    assert store.parent_entry(DENSIFIERS, DENSIFIERS.get("adc")) is None
    node = store.node(DENSIFIERS.get("anisotropic").Config, "anisotropic", ("adc", DENSIFIERS.get("adc").Config))
    assert node["defaults"] == ["adc", "_self_"] and set(node) == {"defaults", "name", "reset_opacity", "max_gaussians",
                                                                  "anisotropy", "extent"}  # fmt: skip
    assert dataclasses.is_dataclass(DENSIFIERS.get("kl").Config)
