"""``avatarkit train``: compose a method from config groups and train it."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

import hydra
import yaml
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from avatarkit.cli import reports_errors
from avatarkit.engine import checkpoint
from avatarkit.engine.avatar import find_run
from avatarkit.engine.losses import LossConfig
from avatarkit.engine.schedule import PaperSchedule
from avatarkit.engine.trainer import LearningRates, Trainer, TrainSettings
from avatarkit.errors import AvatarkitError
from avatarkit.export.source import start_training_from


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
        try:
            plain = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
            check_config(plain)
            trainer = Trainer(plain, run_dir)
            if cfg.init_from:
                start_training_from(trainer, Path(str(cfg.init_from)))
        except Exception:
            _remove_if_only_setup_files(run_dir)
            raise
    stats = trainer.fit()
    print(f"run: {run_dir}")
    return stats.get("psnr", float("nan"))


#: Top-level keys of a run config besides the sections checked against their dataclasses.
_TOP_KEYS = {"data", "body_model", "deformer", "densifier", "rasterizer", "render", "method_name", "subject",
             "seed", "resume", "outputs", "init_from"}  # fmt: skip


def check_config(cfg: dict[str, Any]) -> None:
    """Refuses keys that no setting reads and a seed that is not an integer.

    Keys added with ``+`` pass Hydra's own check, and the settings dataclasses would
    report them as a bare ``TypeError``; here they are named with the accepted ones.

    Args:
        cfg: the resolved run config (plain dicts).
    """
    sections = {"train": TrainSettings, "lr": LearningRates, "loss": LossConfig, "schedule": PaperSchedule}
    unknown = sorted(set(cfg) - _TOP_KEYS - set(sections))
    if unknown:
        raise AvatarkitError(f"unknown top-level key(s) {unknown}; accepted: {sorted(_TOP_KEYS | set(sections))}")
    for name, settings in sections.items():
        known = {f.name for f in dataclasses.fields(settings)}
        section = cfg.get(name)
        if not isinstance(section, dict):
            raise AvatarkitError(f"'{name}' must be a mapping of settings, got {section!r}")
        extra = sorted(set(section) - known)
        if extra:
            raise AvatarkitError(f"{name}: unknown key(s) {extra}; accepted: {sorted(known)}")
    seed = cfg.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise AvatarkitError(f"seed must be an integer, got {seed!r}")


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
