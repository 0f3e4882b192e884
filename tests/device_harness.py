"""A stand-in for a GPU on machines without one: tensors on PyTorch's ``meta`` device that
carry real values in host memory.

Inside :func:`host_backed_device`, a factory given ``device="meta"`` (or ``.to("meta")``)
makes a :class:`OnDevice` tensor: it reports ``device.type == "meta"`` and holds a CPU
tensor that every op computes on, so data-dependent code (boolean masks, ``nonzero``,
densification, ``.item()``) runs as it would on CUDA and gives the CPU's values. What
fails on CUDA fails here, with the op named:

- an op mixing a device tensor with a CPU tensor that has dimensions (CUDA, too, takes
  0-dim CPU tensors as scalars);
- a draw on the device with a CPU ``torch.Generator``;
- ``.numpy()`` of a device tensor (numba kernels, the CPU-only paths).

A tensor created without ``device=`` stays a plain CPU tensor, so a component that forgets
its device fails at the first op that meets the run's tensors.
"""

from __future__ import annotations

import contextlib
from typing import Any, Iterator

import torch
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten, tree_map

DEVICE = torch.device("meta")


class DeviceMixError(RuntimeError):
    """An op met tensors of two devices, or a generator of another device."""


class OnDevice(torch.Tensor):
    """A tensor that says it lives on :data:`DEVICE` and holds its values in ``host``."""

    host: torch.Tensor

    @staticmethod
    def __new__(cls, host: torch.Tensor) -> "OnDevice":
        out = torch.Tensor._make_wrapper_subclass(
            cls, host.size(), strides=host.stride(), storage_offset=host.storage_offset(), dtype=host.dtype,
            layout=host.layout, device=DEVICE, requires_grad=host.requires_grad,
        )  # fmt: skip
        out.host = host
        return out

    def __repr__(self) -> str:  # noqa: D105
        return f"OnDevice({self.host!r})"

    @classmethod
    def __torch_dispatch__(cls, func, types, args=(), kwargs=None):  # noqa: D105
        return _run(func, args, kwargs or {})


#: Ops whose index tensors may be on the CPU while the indexed tensor is on CUDA.
_INDEXING = {torch.ops.aten.index.Tensor, torch.ops.aten.index_put.default, torch.ops.aten.index_put_.default,
             torch.ops.aten._index_put_impl_.default}  # fmt: skip


def _is_device(spec: Any) -> bool:
    return spec is not None and torch.device(spec).type == DEVICE.type


def _run(func, args: tuple, kwargs: dict) -> Any:
    leaves, _ = tree_flatten((args, kwargs))
    on_device = [t for t in leaves if isinstance(t, OnDevice)]
    target = kwargs.get("device")
    to_device = _is_device(target)
    generator = kwargs.get("generator")
    if (to_device or on_device) and generator is not None and generator.device.type != DEVICE.type:
        raise DeviceMixError(f"{func}: a {generator.device.type} generator draws on the device")
    hollow = [t for t in leaves if isinstance(t, torch.Tensor) and not isinstance(t, OnDevice) and t.is_meta]
    if hollow:  # made where the harness cannot see (a factory it does not wrap)
        raise DeviceMixError(f"{func}: a device tensor of shape {list(hollow[0].shape)} holds no values")
    if on_device and func is not torch.ops.aten.copy_.default:  # copy_ crosses devices, as on CUDA
        # CUDA's advanced indexing takes index tensors on the CPU too (t[idx], t[idx] = v).
        indices = tree_flatten(args[1])[0] if func in _INDEXING and len(args) > 1 else []
        host = [t for t in leaves if isinstance(t, torch.Tensor) and not isinstance(t, OnDevice) and t.dim() > 0
                and not any(t is i for i in indices)]  # fmt: skip
        if host:
            raise DeviceMixError(f"{func}: device tensors meet a CPU tensor of shape {list(host[0].shape)}")
    if to_device:
        kwargs = {**kwargs, "device": torch.device("cpu")}
    if "generator" in kwargs and generator is not None and generator.device.type == DEVICE.type:
        kwargs = {**kwargs, "generator": None}
    out = func(*tree_map(lambda t: t.host if isinstance(t, OnDevice) else t, args),
               **tree_map(lambda t: t.host if isinstance(t, OnDevice) else t, kwargs))  # fmt: skip
    leaves_to_host = target is not None and torch.device(target).type == "cpu"
    if leaves_to_host or not (on_device or to_device):
        return out
    return tree_map(lambda t: OnDevice(t) if isinstance(t, torch.Tensor) and not isinstance(t, OnDevice) else t, out)


class _Mode(TorchDispatchMode):
    """Sees the factory calls (no tensor argument) that name the device."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: D105
        return _run(func, args, kwargs or {})


#: Constructors from Python data, which build their tensor below the dispatcher.
_FROM_DATA = {torch.tensor, torch.as_tensor, torch.asarray, torch.Tensor.new_tensor}


class _DataMode(TorchFunctionMode):
    """Builds tensors from Python data (``torch.tensor(x, device=...)``, ``t.new_tensor(x)``)
    on the host and wraps them, where PyTorch would make a tensor without values."""

    def __torch_function__(self, func, types, args=(), kwargs=None):  # noqa: D105
        kwargs = kwargs or {}
        if func is torch.Tensor.tolist and isinstance(args[0], OnDevice):  # a sync, as on CUDA
            return args[0].host.tolist()
        if func in (torch.Tensor.__getitem__, torch.Tensor.__setitem__) and isinstance(args[0], OnDevice):
            # A list index becomes an index tensor below the dispatcher; CUDA builds it on the CPU.
            args = (args[0], tree_map(_host_index, args[1], is_leaf=lambda x: isinstance(x, list)), *args[2:])
        if func in _FROM_DATA:
            if func is torch.Tensor.new_tensor and isinstance(args[0], OnDevice) and "device" not in kwargs:
                return OnDevice(args[0].host.new_tensor(*args[1:], **kwargs))
            if _is_device(kwargs.get("device")):
                data = args[0].host if isinstance(args[0], OnDevice) else args[0]
                return OnDevice(func(data, *args[1:], **{**kwargs, "device": torch.device("cpu")}))
        return func(*args, **kwargs)


def _host_index(index: Any) -> Any:
    return torch.tensor(index) if isinstance(index, list) else index


@contextlib.contextmanager
def host_backed_device() -> Iterator[torch.device]:
    """Inside, ``device="meta"`` makes host-backed device tensors; yields that device."""
    with _DataMode(), _Mode():
        yield DEVICE


def on_device(t: Any) -> bool:
    """Whether ``t`` is a tensor on the stand-in device."""
    return isinstance(t, OnDevice)
