"""Builders shared by tests and benchmarks: composed run configs and trained tiny runs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf, open_dict

#: Overrides that make any run small and fast on CPU, on the small procedural subjects.
FAST = ["debug=tiny", "data.variant=procedural", "data.resolution=64", "data.n_frames=4", "data.n_cameras=4"]

#: Per-method shrinking of the parts whose paper sizes dominate a tiny run's time.
METHOD_FAST = {
    "gart": ["deformer.voxel_resolution=16", "deformer.voxel_smoothing=2"],
    "hugs": ["deformer.init_count=0", "deformer.triplane_resolution=32", "deformer.triplane_prefit_steps=10"],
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


def method_names() -> list[str]:
    conf = Path(__file__).resolve().parents[1] / "avatarkit" / "conf" / "method"
    return sorted(p.stem for p in conf.glob("*.yaml"))
