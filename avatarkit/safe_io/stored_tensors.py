"""Checks on the tensors of a loaded checkpoint or avatar file, before anything copies them.

``torch.load`` rebuilds each tensor as a view of a storage read from the file. A crafted
file can give a small storage a huge shape with zero strides: it loads in kilobytes, and
the first copy (``clone``, ``contiguous``, an optimizer step) allocates the whole shape.
Here every tensor must be a plain strided view that fits in its storage without
overlapping itself, so no tensor is larger than the bytes the file holds; and float
values must be finite, so NaN parameters are refused at load rather than rendered blank.
"""

from __future__ import annotations

import re
from typing import Any, Iterator

import torch

from avatarkit.errors import AvatarkitError


def walk(obj: Any, prefix: str = "") -> Iterator[tuple[str, torch.Tensor]]:
    """Every tensor inside nested dicts, lists and tuples, with its dotted key."""
    if isinstance(obj, torch.Tensor):
        yield prefix, obj
    elif isinstance(obj, dict):
        for key, value in obj.items():
            yield from walk(value, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            yield from walk(value, f"{prefix}[{i}]")


def check_layout(key: str, t: torch.Tensor, where: str) -> None:
    """Refuses a tensor that is not a non-overlapping strided view inside its storage."""
    if t.layout != torch.strided:
        raise AvatarkitError(f"{where}: '{key}' is a {t.layout} tensor; only dense tensors are stored")
    dims = sorted((st, size) for size, st in zip(t.shape, t.stride()) if size > 1)
    reach = 0  # the furthest element offset the dimensions seen so far can address
    for stride, size in dims:
        if stride <= reach:
            raise AvatarkitError(f"{where}: '{key}' has shape {list(t.shape)} with strides {list(t.stride())}, which "
                                 "overlap in memory; the file declares more values than it holds")  # fmt: skip
        reach += stride * (size - 1)
    needed = (t.storage_offset() + reach + 1) * t.element_size() if t.numel() else 0
    if needed > t.untyped_storage().nbytes():
        raise AvatarkitError(f"{where}: '{key}' needs {needed} bytes, its storage holds {t.untyped_storage().nbytes()}")


def check_tensors(obj: Any, where: str, finite: bool = True) -> int:
    """Checks every tensor in ``obj``; returns the bytes they hold.

    Args:
        obj: the loaded state.
        where: the file, for messages.
        finite: also refuse NaN/Inf in floating-point tensors.
    """
    total, storages = 0, {}
    for key, t in walk(obj):
        check_layout(key, t, where)
        total += t.numel() * t.element_size()
        storages[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        if finite and (t.is_floating_point() or t.is_complex()):
            bad = int((~torch.isfinite(t)).sum())
            if bad:
                raise AvatarkitError(f"{where}: '{key}' holds {bad} NaN/Inf value(s); the file is damaged")
    # Views may share a storage (tied weights), but not so many that copies outgrow the file.
    if total > 2 * sum(storages.values()) + (1 << 20):
        raise AvatarkitError(f"{where}: its tensors view {total} bytes of {sum(storages.values())} stored; "
                             "the file declares more values than it holds")  # fmt: skip
    return total


def check_gaussians(gaussians: Any, sh_degree: int, where: str, max_count: int = 0) -> int:
    """The per-Gaussian tensors: one shared count N, the SH size ``sh_degree`` implies, a cap.

    Args:
        gaussians: ``{"params": {...}, "attrs": {...}}`` of tensors.
        sh_degree: the stored SH degree; ``sh_rest`` must be [N, (d+1)²-1, 3].
        where: the file, for messages.
        max_count: the densifier's cap (0: none).

    Returns:
        N.
    """
    if not isinstance(gaussians, dict):
        raise AvatarkitError(f"{where}: 'gaussians' must hold 'params' and 'attrs', found {type(gaussians).__name__}")
    for group in ("params", "attrs"):
        tensors = gaussians.get(group)
        if not isinstance(tensors, dict) or not all(isinstance(v, torch.Tensor) for v in tensors.values()):
            raise AvatarkitError(f"{where}: 'gaussians.{group}' must map names to tensors")
    tensors = {**gaussians["params"], **gaussians["attrs"]}
    sizes = {k: (v.shape[0] if v.dim() else None) for k, v in tensors.items()}
    if not gaussians["params"] or len(set(sizes.values())) != 1 or None in sizes.values():
        raise AvatarkitError(f"{where}: per-Gaussian tensors must share their first dimension, found {sizes}")
    n = next(iter(sizes.values()))
    expected = {"means": (3,), "quats": (4,), "scales": (3,), "sh_dc": (1, 3), "sh_rest": ((sh_degree + 1) ** 2 - 1, 3)}
    for name, tail in expected.items():
        if name in tensors and tuple(tensors[name].shape[1:]) != tail:
            raise AvatarkitError(f"{where}: 'gaussians.{name}' is {list(tensors[name].shape)}, expected "
                                 f"[{n}, {', '.join(map(str, tail))}] for SH degree {sh_degree}")  # fmt: skip
    if max_count and n > max_count:
        raise AvatarkitError(f"{where}: holds {n} Gaussians, more than the run's densifier.max_gaussians={max_count}")
    return n


def load_failure(exc: Exception) -> str:
    """torch.load's refusal in one line, without its advice to load the file unsafely."""
    text = str(exc)
    if not text.startswith("Weights only load failed"):
        lines = [line.strip() for line in text.splitlines() if line.strip()]
        return lines[0] if lines else type(exc).__name__
    body = text.split("Check the documentation")[0]
    if "WeightsUnpickler error:" in body:
        body = body.split("WeightsUnpickler error:", 1)[1]
    else:  # the reason follows torch's paragraph on weights_only
        body = body.split("trusted source.", 1)[-1]
    detail = " ".join(body.split())
    detail = re.sub(r" was not an allowed global by default\..*", " is not allowed", detail)
    detail = re.sub(r"^Trying to load unsupported GLOBAL (\S+) whose module (\S+) is blocked\.?$",
                    r"global \1 is not allowed (module \2 is blocked)", detail)  # fmt: skip
    detail = re.sub(r"^Unsupported operand \d+$", "not a torch archive, or a pickle with opcodes torch refuses", detail)
    return f"holds something other than tensors and plain data ({detail or 'refused'})"
