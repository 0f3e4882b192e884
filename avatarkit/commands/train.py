"""``avatarkit train``: compose a method from config groups and train it."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

import avatarkit.conf  # noqa: F401  (stores the components' default nodes before Hydra composes)
from avatarkit.cli import reports_errors
from avatarkit.commands.run_folder import RunLock, remove_refused
from avatarkit.avatar import checkpoint, run_config
from avatarkit.avatar.run import find_run
from avatarkit.engine.losses import LossConfig
from avatarkit.engine.schedule import PaperSchedule
from avatarkit.engine.trainer import LearningRates, Trainer, TrainSettings
from avatarkit.errors import AvatarkitError
from avatarkit.engine.init_from import start_training_from


@hydra.main(version_base="1.3", config_path="pkg://avatarkit.conf", config_name="train")
@reports_errors
def main(cfg: DictConfig) -> float:
    """Trains and returns the final training PSNR, the objective for Hydra sweepers.

    The run folder is locked while this process trains in it; bad input found while
    setting up removes what this invocation created and nothing else.
    """
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    if cfg.resume:
        # The run continues in its own folder with its own config; this invocation's is dropped.
        try:
            resumed = find_run(str(cfg.resume), cfg.outputs)
        except Exception:
            remove_refused(run_dir)
            raise
        if not _same(run_dir, resumed):
            remove_refused(run_dir)
        with RunLock(resumed):
            trainer = Trainer(run_config.read(resumed), resumed)
            trainer.load_state(checkpoint.load(checkpoint.latest(resumed)))
            stats = trainer.fit()
        run_dir = resumed
    else:
        with RunLock(run_dir):  # a folder another process trains in is refused, and left alone
            try:
                plain = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
                check_config(plain)
                trainer = Trainer(plain, run_dir)
                if cfg.init_from:
                    start_training_from(trainer, Path(str(cfg.init_from)))
                check_cap(len(trainer.avatar.gaussians), plain["densifier"], str(cfg.init_from or ""))
            except Exception:
                remove_refused(run_dir)
                raise
            stats = trainer.fit()
    print(f"run: {run_dir}")
    return stats.get("psnr", float("nan"))


def _same(a: Path, b: Path) -> bool:
    return a.exists() and b.exists() and a.resolve() == b.resolve()


#: Top-level keys of a run config besides the sections checked against their dataclasses.
_TOP_KEYS = {"data", "body_model", "deformer", "densifier", "rasterizer", "render", "method_name", "subject",
             "seed", "device", "resume", "outputs", "init_from"}  # fmt: skip


def check_cap(n: int, densifier: dict[str, Any], init_from: str) -> None:
    """Refuses a start with more Gaussians than ``densifier.max_gaussians`` allows: every
    checkpoint of the run would hold more than its own config permits, and eval, export and
    resume would refuse them after the whole training.

    Args:
        n: the Gaussians training starts from.
        densifier: the run's densifier settings.
        init_from: the avatar file they came from ('' for the deformer's initial ones).
    """
    cap = densifier.get("max_gaussians", 0)
    if isinstance(cap, int) and not isinstance(cap, bool) and 0 < cap < n:
        start = f"the avatar init_from={init_from} holds" if init_from else "the deformer starts from"
        raise AvatarkitError(f"densifier.max_gaussians={cap} is below the {n} Gaussians {start}; the run's own "
                             "checkpoints would be refused when read: raise it (0: no cap) or start from fewer")  # fmt: skip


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
    for key, value in _integers(cfg, ("data", "deformer", "densifier", "schedule")):
        if value < 0:
            raise AvatarkitError(f"{key} must be ≥ 0 (a count, size, step or seed), got {value}")


def _integers(cfg: dict[str, Any], sections: tuple[str, ...]) -> list[tuple[str, int]]:
    """Every integer setting below ``sections``, by dotted key: each is a count, a size, a
    step or a seed, none of which may be negative."""
    found, todo = [], [(name, cfg.get(name)) for name in sections]
    while todo:
        key, value = todo.pop()
        if isinstance(value, dict):
            todo += [(f"{key}.{k}", v) for k, v in value.items()]
        elif isinstance(value, int) and not isinstance(value, bool):
            found.append((key, value))
    return sorted(found)
