"""The run folder of ``avatarkit train``: new or empty, locked while training, removed only if made here.

Hydra creates the run folder and writes ``.hydra/`` into it before the task starts, so
:class:`RunFolderGuard` (a Hydra callback, see ``conf/train.yaml``) looks at it first: an
existing folder with content is refused unless the run resumes, and the folders this
invocation is about to create are recorded. A refused run then removes exactly those.
"""

from __future__ import annotations

import os
import shutil
import socket
from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from avatarkit.cli import CommandFailed
from avatarkit.errors import AvatarkitError

#: Folders this process found missing and Hydra was about to create, outermost last.
_CREATED: list[Path] = []
#: What Hydra writes into a run folder before the task runs (and this command after).
SETUP_FILES = (".hydra", "train.log", "config.yaml")
LOCK = "train.lock"


def _absolute(path: Path) -> Path:
    return Path(os.path.abspath(path))  # as Hydra spells runtime.output_dir


def _missing_ancestors(path: Path) -> list[Path]:
    """``path`` and its parents that do not exist yet, innermost first."""
    missing = []
    for p in (path, *path.parents):
        if p.exists():
            break
        missing.append(p)
    return missing


def check_new(path: Path, resume: Any) -> None:
    """Refuses an existing non-empty run folder (unless resuming) and records what will be created."""
    path = _absolute(path)
    if path.exists() and not path.is_dir():
        raise AvatarkitError(f"{path}: the run folder exists and is not a folder; nothing was written")
    if path.is_dir() and any(path.iterdir()) and not resume:
        raise AvatarkitError(f"{path}: the run folder exists and is not empty; give a new hydra.run.dir, "
                             f"or continue that run with resume={path}")  # fmt: skip
    _CREATED[:] = _missing_ancestors(path)


class RunFolderGuard(Callback):
    """Checks the run folder before Hydra creates it (single runs and the sweep folder of ``-m``).

    Hydra turns a callback's ``Exception`` into a warning and carries on, so a refusal
    leaves as :class:`~avatarkit.cli.CommandFailed`, which it lets through.
    """

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        self._check(config, "hydra.run.dir")

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        self._check(config, "hydra.sweep.dir")

    @staticmethod
    def _check(config: DictConfig, key: str) -> None:
        HydraConfig.instance().set_config(config)  # the folder interpolates hydra:runtime.choices
        try:
            check_new(Path(str(OmegaConf.select(config, key))), OmegaConf.select(config, "resume"))
        except AvatarkitError as exc:
            raise CommandFailed(exc) from exc


def created_here(run_dir: Path) -> list[Path]:
    """``run_dir`` and the parents of it this invocation created, innermost first; [] if it existed."""
    run_dir = _absolute(run_dir)
    if not any(run_dir == c or c in run_dir.parents for c in _CREATED):
        return []
    outermost = _CREATED[-1]
    return [run_dir, *(p for p in run_dir.parents if p == outermost or outermost in p.parents)]


def remove_refused(run_dir: Path) -> None:
    """After a refused start: removes the folders this invocation made, or only its setup files.

    A folder that existed before (empty, or the run being resumed) keeps everything but
    what Hydra and this command wrote into it just now.
    """
    run_dir = _absolute(run_dir)
    made = created_here(run_dir)
    if made:
        shutil.rmtree(run_dir, ignore_errors=True)
        for folder in made[1:]:
            try:
                folder.rmdir()  # only while empty: a sibling run may have appeared meanwhile
            except OSError:
                break
        return
    for name in SETUP_FILES:
        path = run_dir / name
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)


class RunLock:
    """``train.lock`` in a run folder while one process trains in it.

    The file names the process (host and PID). A lock left by a process that no longer
    runs on this host is taken over; one held by a live process, or by another host, is
    refused with the file's name.
    """

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / LOCK
        self.owner = f"{socket.gethostname()} {os.getpid()}"

    def __enter__(self) -> "RunLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                self._take_over_if_stale()
                continue
            with os.fdopen(fd, "w") as f:
                f.write(self.owner + "\n")
            return self
        raise AvatarkitError(f"{self.path}: could not be created; another process keeps taking the lock")

    def _take_over_if_stale(self) -> None:
        try:
            host, pid = self.path.read_text().split()
            pid_value = int(pid)
        except (OSError, ValueError):
            raise AvatarkitError(f"{self.path}: a lock file that names no process; if no training runs in "
                                 "this folder, delete it") from None  # fmt: skip
        if host != socket.gethostname():
            raise AvatarkitError(f"{self.path}: the run folder is locked by process {pid_value} on {host}; "
                                 "if that training has ended, delete the lock file")  # fmt: skip
        if _alive(pid_value):
            raise AvatarkitError(f"{self.path}: the run folder is in use by training process {pid_value}; "
                                 "wait for it or give another folder")  # fmt: skip
        self.path.unlink(missing_ok=True)  # the process that held it is gone

    def __exit__(self, *exc: Any) -> None:
        try:
            if self.path.read_text().strip() == self.owner:
                self.path.unlink()
        except OSError:
            pass


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True
