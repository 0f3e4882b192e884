"""``train init_from=FILE``: a new run that starts from an avatar file's Gaussians and deformer."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from avatarkit.avatar import avatar_file
from avatarkit.errors import AvatarkitError
from avatarkit.safe_io import yaml_text

if TYPE_CHECKING:  # the trainer imports nothing of this module; the annotation only names it
    from avatarkit.engine.trainer import Trainer


def start_training_from(trainer: Trainer, path: Path) -> None:
    """Loads an avatar file's Gaussians and deformer state into a new run (``train init_from=FILE``).

    The run's method must match the avatar's: same body model and deformer, per-Gaussian
    tensors of the same trailing shapes (so the same SH degree), the same deformer state.
    """
    state = avatar_file.read(path)
    saved = yaml_text.load(state["config"], f"{path}: 'config'")
    for key in ("body_model", "deformer"):
        if saved[key]["name"] != trainer.cfg[key]["name"]:
            raise AvatarkitError(f"{path}: the avatar uses {key} '{saved[key]['name']}', this run "
                                 f"'{trainer.cfg[key]['name']}'; pass {key}={saved[key]['name']}")  # fmt: skip
    current = trainer.avatar.gaussians.tensors()
    stored = {**state["gaussians"]["params"], **state["gaussians"]["attrs"]}
    if set(stored) != set(current):
        raise AvatarkitError(f"{path}: the avatar's Gaussians hold {sorted(stored)}, this run's deformer {sorted(current)}")
    for name, value in stored.items():
        if value.shape[1:] != current[name].shape[1:]:
            raise AvatarkitError(f"{path}: Gaussian '{name}' is [N, {', '.join(map(str, value.shape[1:]))}] there, "
                                 f"[N, {', '.join(map(str, current[name].shape[1:]))}] in this run "
                                 "(another train.sh_degree or deformer setting?)")  # fmt: skip
    own = trainer.avatar.deformer.state_dict()
    diff = sorted(k for k in set(own) | set(state["deformer"])
                  if k not in own or k not in state["deformer"] or own[k].shape != state["deformer"][k].shape)  # fmt: skip
    if diff:
        raise AvatarkitError(f"{path}: deformer state does not fit this run's deformer (differs at {diff[:5]})")
    trainer.start_from(state["gaussians"], state["deformer"])
