"""A run folder's ``config.yaml``: read with errors that name it, hashed for results records."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import yaml

from avatarkit.errors import AvatarkitError
from avatarkit.safe_io import yaml_text


def read(run_dir: Path) -> dict[str, Any]:
    """The run config a run folder holds (plain dicts).

    Args:
        run_dir: the run folder.
    """
    path = Path(run_dir) / "config.yaml"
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
