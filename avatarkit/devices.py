"""The device a command runs on: the ``device`` setting, moving data to it and off it, and
the one-line message for running out of its memory.

``auto`` is CUDA when PyTorch sees a device, else the CPU; ``cpu``, ``cuda`` and
``cuda:N`` name one. Where PyTorch sees several GPUs, ``auto`` claims one that no other
avatarkit process on this host holds (:func:`claim_gpu`), so the parallel jobs of a sweep
spread over the GPUs. Everything a run touches lives on that device; files (checkpoints,
avatar files) hold CPU tensors only, so a run trained on one device is read on any other.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import sys
import time
from pathlib import Path
from typing import IO, Any, Iterator, NamedTuple

import torch

from avatarkit.errors import AvatarkitError
from avatarkit.paths import cache_dir

#: What ``device=`` takes, for messages.
CHOICES = "'auto', 'cpu', 'cuda' or 'cuda:N'"


class GpuClaim(NamedTuple):
    """A GPU this process holds: its index and the open lock file whose flock holds it."""

    index: int
    lock: IO[str]


#: This process's claim, kept open for the life of the process: the kernel releases the
#: flock when the process exits or dies, so no claim outlives its holder.
_claim: GpuClaim | None = None


def resolve_device(spec: str | torch.device) -> torch.device:
    """The device ``spec`` names, checked against what PyTorch sees.

    Args:
        spec: ``auto``, ``cpu``, ``cuda``, ``cuda:N`` (or a ``torch.device``).

    Raises:
        AvatarkitError: an unknown name, or a CUDA device that is not visible.
    """
    if isinstance(spec, torch.device):
        return spec
    text = str(spec).strip()
    if text == "auto":
        return _auto_device()
    try:
        device = torch.device(text)
    except (RuntimeError, ValueError):
        raise AvatarkitError(f"device={text!r} is not a device; expected {CHOICES}") from None
    if device.type == "cpu":
        return torch.device("cpu")
    if device.type != "cuda":
        raise AvatarkitError(f"device={text!r}: avatarkit runs on {CHOICES}")
    if not torch.cuda.is_available():
        raise AvatarkitError(f"device={text}: no CUDA device is visible to PyTorch "
                             f"(torch {torch.__version__}); use device=cpu or device=auto")  # fmt: skip
    count = torch.cuda.device_count()
    index = 0 if device.index is None else device.index
    if index >= count:
        raise AvatarkitError(f"device={text}: PyTorch sees {count} CUDA device(s) (cuda:0 to cuda:{count - 1})")
    return torch.device("cuda", index)


def _auto_device() -> torch.device:
    """``auto``: the CPU, the one GPU, or of several the one this process claims."""
    if not torch.cuda.is_available():
        return torch.device("cpu")
    count = torch.cuda.device_count()
    if count == 1:
        return torch.device("cuda", torch.cuda.current_device())
    global _claim
    if _claim is None:  # later calls (eval after train, a reused joblib worker) keep the same GPU
        _claim = claim_gpu(count, gpu_lock_dir())
    # Calls that take no device (torch.cuda.manual_seed, extensions launching on the current
    # device) then act on the claimed GPU rather than cuda:0.
    torch.cuda.set_device(_claim.index)
    return torch.device("cuda", _claim.index)


def gpu_lock_dir() -> Path:
    """The folder of this host's GPU claims, one ``<index>.lock`` per GPU.

    The host name keeps hosts apart where the cache is on a shared home folder: NFS passes
    flock on to the server, so without it the nodes of a cluster would claim each other's GPUs.
    """
    return cache_dir("gpu-locks", socket.gethostname())


def claim_gpu(count: int, folder: Path, *, poll_s: float = 5.0, timeout_s: float | None = None) -> GpuClaim:
    """The first of ``count`` GPUs that no other process holds, held until the claim's file closes.

    A GPU is held through an exclusive flock on ``folder/<index>.lock``; the lock file holds
    the holder's pid, for the message. When all are held it polls every ``poll_s`` seconds,
    saying so once on stderr.

    Args:
        count: how many GPUs PyTorch sees (indices are PyTorch's, after CUDA_VISIBLE_DEVICES).
        folder: where the lock files are.
        poll_s: seconds between tries while every GPU is held.
        timeout_s: give up after this many seconds of waiting (None: wait for as long as it takes).

    Raises:
        AvatarkitError: every GPU was still held after ``timeout_s``.
    """
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    said = False
    while True:
        claim = _try_claim(count, folder)
        if claim is not None:
            return claim
        busy = _holders(count, folder)
        if deadline is not None and time.monotonic() >= deadline:
            raise AvatarkitError(f"device=auto: every GPU ({busy}) was still claimed after {timeout_s:g} s "
                                 f"(locks in {folder})")  # fmt: skip
        if not said:
            print(f"avatarkit: device=auto: every GPU is claimed by another avatarkit process on this host "
                  f"({busy}; locks in {folder}); waiting for one to be freed", file=sys.stderr, flush=True)  # fmt: skip
            said = True
        time.sleep(poll_s)


def _try_claim(count: int, folder: Path) -> GpuClaim | None:
    """The first GPU whose lock this call takes, or None when all are held."""
    for index in range(count):
        # "a" creates the file without truncating the pid of a process that holds it.
        lock = open(folder / f"{index}.lock", "a", encoding="utf-8")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.close()
            continue
        lock.truncate(0)
        lock.write(f"{os.getpid()}\n")
        lock.flush()
        return GpuClaim(index, lock)
    return None


def _holders(count: int, folder: Path) -> str:
    """``cuda:0 (pid 123), ...``: who holds each GPU, as their lock files say."""
    def pid(index: int) -> str:
        try:
            return (folder / f"{index}.lock").read_text(encoding="utf-8").strip() or "?"
        except OSError:
            return "?"

    return ", ".join(f"cuda:{i} (pid {pid(i)})" for i in range(count))


def to_device(value: Any, device: torch.device) -> Any:
    """``value`` with every tensor in it (dicts, lists, tuples) moved to ``device``."""
    if torch.is_tensor(value):
        return value.to(device)
    if isinstance(value, dict):
        return {k: to_device(v, device) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(to_device(v, device) for v in value)
    return value


def to_host(value: Any) -> Any:
    """``value`` with every tensor in it detached onto the CPU: what files hold."""
    if torch.is_tensor(value):
        return value.detach().cpu()
    if isinstance(value, dict):
        return {k: to_host(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(to_host(v) for v in value)
    return value


def peak_memory_mb(device: torch.device) -> float | None:
    """The most memory PyTorch has held on a CUDA ``device`` so far (None elsewhere)."""
    if device.type != "cuda":
        return None
    return torch.cuda.max_memory_allocated(device) / 2**20


@contextlib.contextmanager
def out_of_memory_names(what: str, settings: str) -> Iterator[None]:
    """Turns PyTorch's out-of-memory error on a device into one line naming the settings to lower.

    Args:
        what: what was running ("training", "evaluation").
        settings: the settings that lower the memory it needs, for the message.
    """
    try:
        yield
    except torch.cuda.OutOfMemoryError as exc:  # torch.OutOfMemoryError since torch 2.5, the same class
        # PyTorch's message runs on with allocator advice: keep what failed and what was free.
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "out of memory"
        detail = ". ".join(first.split(". ")[:3]).rstrip(".")
        raise AvatarkitError(f"{what} ran out of device memory ({detail}); lower {settings}") from None


@contextlib.contextmanager
def deterministic_on_cpu(device: torch.device) -> Iterator[None]:
    """Runs the block with PyTorch's deterministic algorithms where ``device`` is the CPU.

    Above 32k rows the CPU backward of advanced indexing (``x[index]``, every per-Gaussian
    gather of face frames or skinning weights) adds with atomics across threads, so two
    runs from the same state differ in the last bit and a resumed run leaves the
    uninterrupted one. The deterministic path sorts the indices instead and costs no more
    on the CPU. On a GPU the rasterizers' backward adds with atomics anyway, so the setting
    is left as the user has it.
    """
    if device.type != "cpu" or torch.are_deterministic_algorithms_enabled():
        yield
        return
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(False, warn_only=warn_only)
