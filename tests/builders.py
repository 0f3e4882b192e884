"""Builders shared by tests and benchmarks: composed run configs and trained tiny runs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf, open_dict

import avatarkit.conf  # noqa: F401  (stores the components' default nodes before Hydra composes)

#: Overrides that make any run small and fast on CPU, on the small procedural subjects.
FAST = ["debug=tiny", "data.variant=procedural", "data.resolution=64", "data.n_frames=4", "data.n_cameras=4"]

#: Per-method shrinking of the parts whose paper sizes dominate a tiny run's time.
METHOD_FAST = {
    "gart": ["deformer.weights.resolution=16", "deformer.weights.smoothing=2"],
    "hugs": ["deformer.init_count=0", "deformer.weights.resolution=32"],
}


def fast(method: str) -> list[str]:
    """FAST plus the method's own shrinking overrides."""
    return [*FAST, *METHOD_FAST.get(method, [])]


def compose_run(overrides: list[str]) -> dict[str, Any]:
    """The resolved ``avatarkit train`` config for ``overrides``, as plain dicts."""
    GlobalHydra.instance().clear()
    with initialize_config_module("avatarkit.conf", version_base="1.3"):
        cfg = compose("train", overrides=overrides, return_hydra_config=True)
        HydraConfig.instance().set_config(cfg)  # resolves ${hydra:runtime.choices.*}
        with open_dict(cfg):
            del cfg["hydra"]
        return OmegaConf.to_container(cfg, resolve=True)


def compose_group(group: str, option: str, overrides: tuple[str, ...] | list[str] = ()) -> dict[str, Any]:
    """One config group's option composed on its own (``+group=option``), as plain dicts.

    Args:
        group: the group (``deformer``).
        option: its option (``gart``).
        overrides: further overrides of keys below the group (``deformer.init_count=0``).
    """
    GlobalHydra.instance().clear()
    with initialize_config_module("avatarkit.conf", version_base="1.3"):
        cfg = compose(overrides=[f"+{group}={option}", *overrides])
        return OmegaConf.to_container(cfg, resolve=True)[group]


def group_options(group: str) -> list[str]:
    """Every option of a config group: its YAML presets and the components' own nodes."""
    GlobalHydra.instance().clear()
    with initialize_config_module("avatarkit.conf", version_base="1.3"):
        return sorted(GlobalHydra.instance().config_loader().get_group_options(group))


def method_names() -> list[str]:
    conf = Path(__file__).resolve().parents[1] / "avatarkit" / "conf" / "method"
    return sorted(p.stem for p in conf.glob("*.yaml"))
