"""The device a command runs on: the ``device`` setting, moving data to it and off it, and
the one-line message for running out of its memory.

``auto`` is CUDA when PyTorch sees a device, else the CPU; ``cpu``, ``cuda`` and
``cuda:N`` name one. Everything a run touches lives on that device; files (checkpoints,
avatar files) hold CPU tensors only, so a run trained on one device is read on any other.
"""

from __future__ import annotations

import contextlib
from typing import Any, Iterator

import torch

from avatarkit.errors import AvatarkitError

#: What ``device=`` takes, for messages.
CHOICES = "'auto', 'cpu', 'cuda' or 'cuda:N'"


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
        return torch.device("cuda", torch.cuda.current_device()) if torch.cuda.is_available() else torch.device("cpu")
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
    except torch.OutOfMemoryError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "out of memory"
        raise AvatarkitError(f"{what} ran out of device memory ({first.split('. ')[0]}); lower {settings}") from None
