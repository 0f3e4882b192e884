"""A run folder: found by path or as the newest run, and its trained avatar rebuilt from the
config and newest checkpoint it holds."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from avatarkit.avatar import checkpoint, run_config
from avatarkit.avatar.avatar import Avatar, build_components, raster_settings, training_shape
from avatarkit.avatar.refinement import LearnedCapture, learned_capture
from avatarkit.data.base import DatasetFormat, Frame
from avatarkit.errors import AvatarkitError
from avatarkit.gaussians import GaussianSet
from avatarkit.rasterizers import RASTERIZERS


@dataclass
class LoadedRun:
    cfg: dict[str, Any]
    data: DatasetFormat
    avatar: Avatar
    step: int
    checkpoint: dict[str, str] | None = None  # the file loaded and its SHA-256
    learned: LearnedCapture = field(default_factory=LearnedCapture)  # refined poses and cameras

    def body_params(self, timestep: int) -> dict[str, np.ndarray]:
        """The timestep's body parameters: the refined ones where training learned them."""
        return self.learned.params(timestep, self.data.body_params(timestep))

    def frames(self, split: str) -> list[Frame]:
        """The split's frames, through the corrected calibration of each refined camera."""
        return [self.learned.frame(f) for f in self.data.frames(split)]


def find_run(run: str, outputs: str = "outputs") -> Path:
    """A run folder by path, or ``last``: the newest run under ``outputs``."""
    if run == "last":
        found = [p for p in Path(outputs).glob("**/config.yaml") if ".hydra" not in p.parts]  # Hydra's own copy
        runs = sorted(found, key=lambda p: p.stat().st_mtime)
        if not runs:
            raise AvatarkitError(f"run=last: no run under {Path(outputs).resolve()} (no config.yaml found)")
        return runs[-1].parent
    path = Path(run)
    if not (path / "config.yaml").is_file():
        raise AvatarkitError(f"{path}: not a run folder (expected {path / 'config.yaml'})")
    return path


def load_run(run_dir: Path, device: torch.device | None = None) -> LoadedRun:
    """Rebuilds a trained avatar from a run folder's config and newest checkpoint, on
    ``device`` (the CPU when None), wherever it was trained."""
    cfg = run_config.read(run_dir)
    data, body, deformer = build_components(cfg)
    state = checkpoint.load(checkpoint.latest(run_dir))
    run_config.check_written_by(state, cfg, run_dir, state["loaded_from"]["file"])
    if not state.get("fitted", True):
        raise AvatarkitError(f"{state['loaded_from']['file']}: saved when a stop request ended the deformer's fit "
                             f"before training; finish the run first: avatarkit train resume={run_dir}")  # fmt: skip
    gaussians = GaussianSet(state["gaussians"]["params"], state["gaussians"]["attrs"])
    deformer.prepare(training_shape(data, body))
    deformer.load_state_dict(state["deformer"])
    avatar = Avatar(body, deformer, gaussians, state["sh_degree"], RASTERIZERS.build(cfg["rasterizer"]),
                    raster_settings(cfg["render"]))  # fmt: skip
    if device is not None:
        avatar.to(device)
    learned = learned_capture(state.get("refinement", {}), state["loaded_from"]["file"])
    return LoadedRun(cfg, data, avatar, state["step"], state["loaded_from"], learned)
