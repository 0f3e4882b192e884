"""A run folder's ``config.yaml``: read with errors that name it, hashed for results records."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import yaml

from avatarkit.errors import AvatarkitError
from avatarkit.safe_io import yaml_text
from avatarkit.safe_io.files import require_file


def read(run_dir: Path) -> dict[str, Any]:
    """The run config a run folder holds (plain dicts).

    Args:
        run_dir: the run folder.
    """
    path = Path(run_dir) / "config.yaml"
    if os.path.lexists(path):
        require_file(path, "run config")  # a FIFO or a link to /dev/zero would block or never end
    try:
        cfg = yaml_text.load(path.read_text(), str(path))
    except FileNotFoundError:
        raise AvatarkitError(f"{path}: missing; not a run folder") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise AvatarkitError(f"{path}: cannot be read ({exc.__class__.__name__}: {exc})") from exc
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or exc.__class__.__name__
        raise AvatarkitError(f"{path}: not valid YAML{at} ({problem})") from exc
    sections = ("data", "body_model", "deformer", "rasterizer", "render")
    if not isinstance(cfg, dict) or not all(isinstance(cfg.get(k), dict) for k in sections):
        found = sorted(cfg) if isinstance(cfg, dict) else type(cfg).__name__
        raise AvatarkitError(f"{path}: expected a run config with sections {list(sections)}, found {found}")
    return cfg


def sha256(run_dir: Path) -> str:
    """SHA-256 of the run folder's ``config.yaml`` bytes."""
    return hashlib.sha256((Path(run_dir) / "config.yaml").read_bytes()).hexdigest()


def config_hash(cfg: dict[str, Any]) -> str:
    """The hash a checkpoint records of the run config that trained it."""
    return hashlib.sha256(json.dumps(cfg, sort_keys=True, default=str).encode()).hexdigest()[:16]


def check_written_by(state: dict[str, Any], cfg: dict[str, Any], run_dir: Path, where: str) -> None:
    """Refuses a checkpoint that another run config wrote: it is not this run's avatar.

    Args:
        state: the loaded checkpoint.
        cfg: the run folder's config.
        run_dir: the run folder, for the message.
        where: the checkpoint file.
    """
    if state.get("config_hash") != config_hash(cfg):
        raise AvatarkitError(f"{where}: written with another config than {Path(run_dir) / 'config.yaml'} "
                             f"(config hash {state.get('config_hash')!r}, the config's {config_hash(cfg)!r}); "
                             "it is not this run's avatar, and resume refuses it too")  # fmt: skip
