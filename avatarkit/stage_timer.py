"""Wall time of the stages of a training step, for profiling; free when switched off.

A :class:`StageTimer` measures one step at a time: ``with timer.step():`` around the
whole step and ``with timer.stage("loss"):`` around each part of it. Stages may nest
(``raster_backward`` runs inside ``backward``); the top-level stages are disjoint, so the
step's time not covered by any of them is reported as ``rest``.

Code below the engine (the rasterizer's autograd functions) marks its own stages with
``@timed("raster_backward")``: they count into the timer that is running the current
step, if any. Switched off (the default), ``stage`` returns one shared null context and
``timed`` calls straight through, so nothing is measured and no key is added.

On a GPU the host has to wait for the queued kernels at each boundary to see their time;
the timer synchronises there only when it is on (``sync=True``).
"""

from __future__ import annotations

import contextlib
import functools
import os
import time
from typing import Any, Callable, Iterator

import torch

#: Set to 1 to profile the stages of every training step (``avatarkit train``).
ENV = "AVATARKIT_STAGE_TIMER"

#: Stages nested in another: reported apart, not subtracted from ``rest``.
NESTED = {"raster_backward": "backward"}

_NULL = contextlib.nullcontext()
_running: StageTimer | None = None  # the timer of the step in progress


class StageTimer:
    """Per-stage wall time of one training step, in milliseconds.

    Args:
        enabled: False makes every method a no-op.
        sync: wait for the GPU at every boundary (needed for CUDA timings).
    """

    def __init__(self, enabled: bool = True, sync: bool = False):
        self.enabled, self.sync = enabled, sync
        self.times: dict[str, float] = {}  # ms of the last step, by stage

    @classmethod
    def from_env(cls) -> "StageTimer":
        """On when ``AVATARKIT_STAGE_TIMER=1``, synchronising when CUDA is in use."""
        on = os.environ.get(ENV, "0") not in ("", "0")
        return cls(on, sync=on and torch.cuda.is_available())

    def _now(self) -> float:
        if self.sync:
            torch.cuda.synchronize()
        return time.perf_counter()

    @contextlib.contextmanager
    def _measure(self, name: str) -> Iterator[None]:
        start = self._now()
        try:
            yield
        finally:
            self.times[name] = self.times.get(name, 0.0) + (self._now() - start) * 1e3

    def stage(self, name: str) -> contextlib.AbstractContextManager:
        """Adds the time of the ``with`` body to stage ``name`` of the current step."""
        return self._measure(name) if self.enabled else _NULL

    @contextlib.contextmanager
    def step(self) -> Iterator[None]:
        """Measures one step: clears the last step's times, sets ``total`` and ``rest``."""
        global _running
        if not self.enabled:
            yield
            return
        self.times = {}
        _running = self
        start = self._now()
        try:
            yield
        finally:
            _running = None
            total = (self._now() - start) * 1e3
            covered = sum(v for k, v in self.times.items() if k not in NESTED)
            self.times |= {"rest": total - covered, "total": total}

    def stats(self) -> dict[str, float]:
        """The last step's times as ``stage_ms/<name>`` keys; empty when off."""
        return {f"stage_ms/{k}": v for k, v in self.times.items()} if self.enabled else {}


def timed(name: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator: counts each call into stage ``name`` of the running step, if one is timed."""

    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def call(*args: Any, **kwargs: Any) -> Any:
            timer = _running
            if timer is None:
                return fn(*args, **kwargs)
            with timer.stage(name):
                return fn(*args, **kwargs)

        return call

    return wrap
