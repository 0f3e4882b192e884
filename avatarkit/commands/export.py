"""``avatarkit export run=DIR``: a posed frame as a world-space INRIA 3DGS PLY."""

from __future__ import annotations

from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from avatarkit.cli import reports_errors
from avatarkit.engine.avatar import body_args, find_run, load_run
from avatarkit.errors import AvatarkitError
from avatarkit.export.ply import write_ply


@hydra.main(version_base="1.3", config_path="pkg://avatarkit.conf", config_name="export")
@reports_errors
def main(cfg: DictConfig) -> None:
    run_dir = find_run(cfg.run, cfg.outputs)
    run = load_run(run_dir)
    timesteps = run.data.timesteps(cfg.split)
    if not timesteps:
        raise AvatarkitError(f"split '{cfg.split}' has no frames")
    timestep = timesteps[0] if cfg.timestep is None else int(cfg.timestep)
    if timestep not in timesteps:
        raise AvatarkitError(f"timestep {timestep} is not in split '{cfg.split}' (has {timesteps[0]}..{timesteps[-1]})")
    with torch.no_grad():
        gs = run.avatar.pose(body_args(run.data.body_params(timestep), torch.float32))
    out = Path(cfg.out) if cfg.out else run_dir / "export" / f"{cfg.split}_{timestep:05d}.ply"
    n = write_ply(out, gs, run.avatar.sh_degree)
    print(f"wrote {n} Gaussians of timestep {timestep} ({cfg.split}) to {out}")
