"""Every setting's default, once: the components' ``Config`` dataclasses as Hydra config nodes.

Each registry entry becomes a node of its config group (``deformer/lbs``,
``densifier/adc``, ``deformer/weights/voxel``, ...) holding ``name`` and its ``Config``
defaults; the training settings become ``settings/{train,schedule,lr,loss}``. The YAML
files beside this module compose these nodes through their defaults lists and hold only
what differs (docs/configuration.md). An entry whose ``Config`` extends another entry's
composes that entry's node and adds only its own fields. A field with ``metadata={"group":
g}`` is a component of its own: it becomes the defaults-list entry ``g: <default>``, a
config group below the entry's.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from hydra.core.config_store import ConfigStore

from avatarkit import registry
from avatarkit.data.perturbation import NOISE_KEYS

#: Registry kind -> the config group its entries are nodes of.
GROUPS = {
    "body_model": "body_model",
    "deformer": "deformer",
    "weight_source": "deformer/weights",
    "densifier": "densifier",
    "rasterizer": "rasterizer",
    # Data presets (conf/data/) also set train and lr keys, so they are global files that
    # compose their format's node into `data`: `- /dataset/zjumocap@data`.
    "dataset": "dataset",
}


def settings_classes() -> dict[str, type]:
    """The run config's sections that are dataclasses of the engine, by section name."""
    from avatarkit.engine.losses import LossConfig
    from avatarkit.engine.schedule import PaperSchedule
    from avatarkit.engine.trainer import LearningRates, TrainSettings

    return {"train": TrainSettings, "schedule": PaperSchedule, "lr": LearningRates, "loss": LossConfig}


def plain(value: Any) -> Any:
    """A default as a config value: tuples become lists, containers are copied."""
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    return value


def defaults(config_cls: type) -> dict[str, Any]:
    """Field name -> default of a ``Config`` dataclass; a field without one is ``???``."""
    out = {}
    for f in dataclasses.fields(config_cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = plain(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = plain(f.default_factory())
        else:
            out[f.name] = "???"
    return out


def node(config_cls: type, name: str, parent: tuple[str, type] | None = None) -> dict[str, Any]:
    """The config node of a registry entry's ``Config`` dataclass.

    Args:
        config_cls: the dataclass.
        name: the registry name the node carries as ``name``.
        parent: (name, Config) of the entry whose node this one composes; the node then
            holds only the fields that are new or whose default differs.
    """
    values = defaults(config_cls)
    inherited = defaults(parent[1]) if parent else {}
    groups = {f.name: f.metadata["group"] for f in dataclasses.fields(config_cls) if "group" in f.metadata}
    entries: list[Any] = [parent[0]] if parent else []
    for key, group in groups.items():
        if key not in inherited:
            entries.append({group: values[key]})
        elif inherited[key] != values[key]:  # the parent's node chose another
            entries.append({f"override {group}": values[key]})
    own = {k: v for k, v in values.items() if k not in groups and (k not in inherited or inherited[k] != v)}
    # _self_ first where no parent is composed, so that ``name`` leads the printed config
    order = [*entries, "_self_"] if parent else ["_self_", *entries]
    return {"defaults": order, "name": name, **own}


def parent_entry(reg: registry.Registry[Any], cls: type) -> tuple[str, type] | None:
    """The entry of ``reg`` that defines the ``Config`` that ``cls``'s ``Config`` is or extends."""
    for base in cls.Config.__mro__:
        for other in reg.names():
            other_cls = reg.get(other)
            if other_cls is not cls and vars(other_cls).get("Config") is base:
                return other, base
    return None


def register() -> None:
    """Stores every node in Hydra's ConfigStore (idempotent)."""
    store = ConfigStore.instance()
    registry.load_all()
    for kind, group in GROUPS.items():
        reg = registry.ALL[kind]
        for name in reg.names():
            cls = reg.get(name)
            entry = node(cls.Config, name, parent_entry(reg, cls))
            if kind == "dataset":  # every format can be perturbed (avatarkit/data/perturbation.py)
                entry |= {key: defaults(noise) for key, noise in NOISE_KEYS.items()}
            store.store(group=group, name=name, node=entry)
    for section, cls in settings_classes().items():
        store.store(group="settings", name=section, package=section, node=defaults(cls))
    # The protocol presets (conf/protocol/) compose this node `@_here_` and hold what differs.
    from avatarkit.eval.protocol import Protocol

    store.store(group="settings", name="protocol", node=plain(dataclasses.asdict(Protocol())))
