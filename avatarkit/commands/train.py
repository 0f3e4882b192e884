"""``avatarkit train``: compose a method from config groups and train it."""

from __future__ import annotations

import shutil
from pathlib import Path

import hydra
import yaml
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from avatarkit.cli import reports_errors
from avatarkit.engine import checkpoint
from avatarkit.engine.avatar import find_run
from avatarkit.engine.trainer import Trainer


@hydra.main(version_base="1.3", config_path="pkg://avatarkit.conf", config_name="train")
@reports_errors
def main(cfg: DictConfig) -> float:
    """Trains and returns the final training PSNR, the objective for Hydra sweepers."""
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    if cfg.resume:
        # The run continues in its own folder with its own config; this invocation's is dropped.
        _remove_if_only_setup_files(run_dir)
        run_dir = find_run(str(cfg.resume), cfg.outputs)
        trainer = Trainer(yaml.safe_load((run_dir / "config.yaml").read_text()), run_dir)
        trainer.load_state(checkpoint.load(checkpoint.latest(run_dir)))
    else:
        plain = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
        try:
            trainer = Trainer(plain, run_dir)
        except Exception:
            _remove_if_only_setup_files(run_dir)
            raise
    stats = trainer.fit()
    print(f"run: {run_dir}")
    return stats.get("psnr", float("nan"))


def _remove_if_only_setup_files(run_dir: Path) -> None:
    """Bad input found while setting up leaves no run folder behind.

    Only a folder holding nothing but what Hydra and this command wrote before training
    is removed, so a run directory pointed at an existing folder is never emptied.
    """
    setup_files = {".hydra", "train.log", "config.yaml"}
    if run_dir.is_dir() and {p.name for p in run_dir.iterdir()} <= setup_files:
        for name in setup_files:
            path = run_dir / name
            shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
        run_dir.rmdir()
        for parent in list(run_dir.parents)[:2]:  # <method>/<subject>/ when they held only this run
            if parent.is_dir() and not any(parent.iterdir()):
                parent.rmdir()
