"""The run folder of ``avatarkit train``: new or empty, locked while training, removed only if made here.

Hydra creates the run folder and writes ``.hydra/`` into it before the task starts, so
:class:`RunFolderGuard` (a Hydra callback, see ``conf/train.yaml``) looks at it first: an
existing folder with content is refused unless it is the very run that ``resume=``
continues, ``hydra.output_subdir`` must stay inside the run folder, and a sweep's job
folders (``hydra.sweep.subdir``) must be distinct and inside the sweep folder. What each
folder held before is recorded, so a refused run removes exactly what this invocation made.
"""

from __future__ import annotations

import os
import shutil
import socket
from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf, open_dict, read_write

from avatarkit.avatar.run import find_run
from avatarkit.cli import CommandFailed
from avatarkit.errors import AvatarkitError
from avatarkit.outputs import missing_folders

#: What Hydra writes into a run folder before the task runs (and this command after).
SETUP_FILES = (".hydra", "train.log", "config.yaml")
LOCK = "train.lock"


class _Plan:
    """A run folder as this process found it: the folders it is about to create, innermost
    first, and which of :data:`SETUP_FILES` were there before."""

    def __init__(self, made: list[Path], before: set[str]):
        self.made, self.before = made, before


#: Run folders this process checked, by absolute path.
_PLANS: dict[Path, _Plan] = {}


def _absolute(path: Path) -> Path:
    return Path(os.path.abspath(path))  # as Hydra spells runtime.output_dir


def _inside(path: Path, folder: Path) -> bool:
    """Whether ``path`` lies strictly below ``folder`` once both are resolved."""
    path, folder = Path(os.path.realpath(path)), Path(os.path.realpath(folder))
    return folder in path.parents


def check_new(path: Path, resume: Any, outputs: str = "outputs", output_subdir: Any = None) -> bool:
    """Refuses a run folder that is not new or empty (unless it is the run being resumed) and records it.

    Args:
        path: the run folder Hydra is about to create.
        resume: the ``resume`` setting (a run folder, ``last`` or None).
        outputs: the ``outputs`` setting, where ``resume=last`` looks.
        output_subdir: ``hydra.output_subdir``, which must stay inside the run folder.

    Returns:
        Whether ``path`` is the resumed run's own folder (Hydra must then not write its files into it).
    """
    path = _absolute(path)
    if os.path.islink(path):
        raise AvatarkitError(f"{path}: the run folder is a symbolic link (to {os.path.realpath(path)}); give a real "
                             "folder as hydra.run.dir; nothing was written")  # fmt: skip
    if os.path.lexists(path) and not path.is_dir():
        raise AvatarkitError(f"{path}: the run folder exists and is not a folder; nothing was written")
    own = False
    if path.is_dir() and any(path.iterdir()):
        if not resume:
            raise AvatarkitError(f"{path}: the run folder exists and is not empty; give a new hydra.run.dir, "
                                 f"or continue that run with resume={path}")  # fmt: skip
        resumed = find_run(str(resume), outputs)
        if os.path.realpath(resumed) != os.path.realpath(path):
            raise AvatarkitError(f"{path}: the run folder exists and is not empty, and resume={resume} continues "
                                 f"{resumed} in its own folder; leave hydra.run.dir out, or give a new one")  # fmt: skip
        own = True
    if output_subdir is not None and not own and not _inside(path / str(output_subdir), path):
        raise AvatarkitError(f"hydra.output_subdir={output_subdir}: leads outside the run folder {path}; Hydra's "
                             "files stay inside it (a relative name such as .hydra), or null for none")  # fmt: skip
    before = {n for n in SETUP_FILES if os.path.lexists(path / n)}
    _PLANS[path] = _Plan(missing_folders(path), before)
    return own


class RunFolderGuard(Callback):
    """Checks the run folder before Hydra creates it (single runs, and every job folder of ``-m``).

    Hydra turns a callback's ``Exception`` into a warning and carries on, so a refusal
    leaves as :class:`~avatarkit.cli.CommandFailed`, which it lets through.
    """

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        HydraConfig.instance().set_config(config)  # the folder interpolates hydra:runtime.choices
        try:
            own = check_new(Path(str(config.hydra.run.dir)), config.get("resume"), str(config.get("outputs")),
                            config.hydra.output_subdir)  # fmt: skip
        except AvatarkitError as exc:
            raise CommandFailed(exc) from exc
        if own:  # the resumed run keeps its own .hydra/; this invocation's overrides are dropped anyway
            with read_write(config.hydra):
                config.hydra.output_subdir = None

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        HydraConfig.instance().set_config(config)
        try:
            sweep_dir = _absolute(Path(str(config.hydra.sweep.dir)))
            check_new(sweep_dir, None)
            _PLANS.pop(sweep_dir)  # the sweep folder is no job's run folder
            if str(OmegaConf.select(config, "hydra.sweeper._target_")).endswith("BasicSweeper"):
                check_jobs(config, sweep_dir)
        except AvatarkitError as exc:
            raise CommandFailed(exc) from exc
        finally:
            HydraConfig.instance().set_config(config)

    def on_job_start(self, config: DictConfig, **kwargs: Any) -> None:
        """Jobs a sweeper of another kind launched: their folder must hold only what Hydra just wrote."""
        job_dir = _absolute(Path(str(config.hydra.runtime.output_dir)))
        if job_dir in _PLANS:
            return
        found = {p.name for p in job_dir.iterdir()} if job_dir.is_dir() else set()
        _PLANS[job_dir] = _Plan([], found)  # what was there cannot be told apart: nothing is removed
        extra = sorted(found - {".hydra", "train.log"})
        if extra:
            raise CommandFailed(AvatarkitError(f"{job_dir}: the job's folder already holds {extra}; another job or "
                                               "run wrote it: give each job its own hydra.sweep.subdir"))  # fmt: skip


def check_jobs(config: DictConfig, sweep_dir: Path) -> None:
    """Every job folder of a basic sweep: inside the sweep folder, one per job, ``output_subdir`` inside it.

    The jobs are composed as the basic launcher will compose them, before any of them runs.
    """
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.override_parser.overrides_parser import OverridesParser

    loader = GlobalHydra.instance().config_loader()
    params = [f"{k}={v}" for k, v in (OmegaConf.select(config, "hydra.sweeper.params") or {}).items()]
    arguments = params + list(OmegaConf.to_container(config.hydra.overrides.task, resolve=False))
    overrides = OverridesParser.create(config_loader=loader).parse_overrides(arguments)
    jobs = [job for batch in BasicSweeper.split_arguments(overrides, None) for job in batch]
    seen: dict[Path, int] = {}
    for num, job in enumerate(jobs):
        job_cfg = loader.load_sweep_config(config, list(job))
        with open_dict(job_cfg):
            job_cfg.hydra.job.id = num
            job_cfg.hydra.job.num = num
        HydraConfig.instance().set_config(job_cfg)
        subdir = str(job_cfg.hydra.sweep.subdir)
        job_dir = _absolute(sweep_dir / subdir)
        if not _inside(job_dir, sweep_dir):
            raise AvatarkitError(f"job {num} ({' '.join(job)}): hydra.sweep.subdir={subdir} leads outside the sweep "
                                 f"folder {sweep_dir}; each job's folder lies inside it")  # fmt: skip
        resolved = Path(os.path.realpath(job_dir))
        if resolved in seen:
            raise AvatarkitError(f"jobs {seen[resolved]} and {num} would both write to {job_dir} "
                                 f"(hydra.sweep.subdir={subdir}); give a subdir that differs per job, such as "
                                 "${hydra.job.num}_<name>; nothing was written")  # fmt: skip
        seen[resolved] = num
        check_new(job_dir, None, output_subdir=job_cfg.hydra.output_subdir)


def created_here(run_dir: Path) -> list[Path]:
    """``run_dir`` and the parents of it this invocation created, innermost first; [] if it existed."""
    plan = _PLANS.get(_absolute(run_dir))
    return list(plan.made) if plan else []


def remove_refused(run_dir: Path) -> None:
    """After a refused start: removes the folders this invocation made, or only its setup files.

    A folder that existed before (empty, or the run being resumed) keeps everything but
    what Hydra and this command wrote into it just now; a folder this process never
    checked loses nothing.
    """
    run_dir = _absolute(run_dir)
    plan = _PLANS.get(run_dir)
    if plan is None:
        return
    if plan.made:
        shutil.rmtree(run_dir, ignore_errors=True)
        for folder in plan.made[1:]:
            try:
                folder.rmdir()  # only while empty: a sibling run may have appeared meanwhile
            except OSError:
                break
        return
    for name in SETUP_FILES:
        path = run_dir / name
        if name in plan.before:
            continue
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)


class RunLock:
    """``train.lock`` in a run folder while one process trains in it (``eval.lock`` while one evaluates it).

    The file names the process (host and PID). A lock left by a process that no longer
    runs on this host is taken over; one held by a live process, or by another host, is
    refused with the file's name.
    """

    def __init__(self, run_dir: Path, name: str = LOCK, what: str = "training"):
        self.path = Path(run_dir) / name
        self.what = what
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
            raise AvatarkitError(f"{self.path}: a lock file that names no process; if no {self.what} runs in "
                                 "this folder, delete it") from None  # fmt: skip
        if host != socket.gethostname():
            raise AvatarkitError(f"{self.path}: the run folder is locked by process {pid_value} on {host}; "
                                 f"if that {self.what} has ended, delete the lock file")  # fmt: skip
        if _alive(pid_value):
            raise AvatarkitError(f"{self.path}: the run folder is in use by {self.what} process {pid_value}; "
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
