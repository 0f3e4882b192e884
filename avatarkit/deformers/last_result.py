"""One computation's last result, reused while its inputs are unchanged.

A training step asks a deformer for the same decode more than once (the forward, then a
regulariser at the same points); recomputing a triplane or an MLP over every Gaussian each
time would double its cost. A tensor's ``_version`` counts its in-place updates (an optimizer
step, a densifier's edit), so the same objects at the same versions, in the same grad mode,
give the same result.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Generic, TypeVar

import torch
from torch import Tensor

T = TypeVar("T")


class LastResult(Generic[T]):
    """Holds ``compute()``'s result for the ``inputs`` it was computed from."""

    def __init__(self) -> None:
        self._inputs: tuple[Tensor, ...] = ()
        self._key: tuple = ()
        self._value: T | None = None

    def get(self, inputs: Sequence[Tensor], compute: Callable[[], T]) -> T:
        """The last result if ``inputs`` are the same tensors as then, none updated in place
        since and the grad mode the same; else ``compute()``'s, kept for next time."""
        inputs = tuple(inputs)
        key = (*(t._version for t in inputs), torch.is_grad_enabled())
        same = len(inputs) == len(self._inputs) and all(a is b for a, b in zip(inputs, self._inputs))
        if not (same and key == self._key):
            self._inputs, self._key, self._value = inputs, key, compute()
        return self._value
