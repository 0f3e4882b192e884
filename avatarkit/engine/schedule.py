"""Training schedules stated in a paper's iterations, scaled to the run's length by one knob,
and the learning-rate curves of the official codes."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from avatarkit.densifiers.base import Schedule
from avatarkit.errors import AvatarkitError

#: Keys of ``schedule.unscaled``: step numbers that are never scaled.
UNSCALED_KEYS = ("lr_end",)


@dataclass(frozen=True)
class PaperSchedule:
    """Iteration numbers as the paper's code uses them.

    A run of ``iterations`` steps multiplies every number here by
    ``iterations / paper_iterations``; intervals are then floored by ``floors`` so that a
    short run does not densify or raise the SH degree every few steps. The exception is
    ``unscaled``: step numbers the official code states apart from its run's length (3DGS's
    ``position_lr_max_steps`` = 30,000 in GauHuman's 1,200-step runs), kept as they are.

    Learning-rate groups are named ``means`` or by an ``lr.extra`` parameter prefix.
    """

    paper_iterations: int = 30000  # the official run's length (3DGS: 30,000)
    densify_from: int = 500  # densify when densify_from < step < densify_until, every densify_every
    densify_until: int = 15000
    densify_every: int = 100
    prune_from: int = 0  # pruning on its own clock (GART): when prune_from < step, every prune_every
    prune_every: int = 0  # 0: prune only when densifying
    opacity_reset_every: int = 3000  # 0: never
    opacity_reset_at: list[int] = field(default_factory=list)  # further opacity resets after exactly these steps
    prune_big_after: int = 3000  # world/screen-size pruning after this step
    sh_up_every: int = 1000  # 0: only at sh_up_at
    sh_up_at: list[int] = field(default_factory=list)  # SH degree +1 at each of these steps
    lr_start: dict[str, int] = field(default_factory=dict)  # group -> its rate is 0 before this step
    lr_end: dict[str, int] = field(default_factory=dict)  # group -> its decay ends here; absent: the run's end
    floors: dict[str, int] = field(default_factory=dict)
    unscaled: dict[str, Any] = field(default_factory=lambda: {"lr_end": {}})  # {lr_end: {group: step}}

    def __post_init__(self) -> None:
        unknown = sorted(set(self.unscaled) - set(UNSCALED_KEYS))
        if unknown:
            raise AvatarkitError(f"schedule.unscaled: unknown key(s) {unknown}; accepted: {list(UNSCALED_KEYS)}")
        both = sorted(set(self.lr_end) & set(self.unscaled.get("lr_end") or {}))
        if both:
            raise AvatarkitError(f"schedule.lr_end and schedule.unscaled.lr_end both set {both}; keep one")

    def scaled(self, iterations: int | None) -> "RunSchedule":
        total = iterations or self.paper_iterations
        f = total / self.paper_iterations

        def at(name: str, value: int | None = None) -> int:
            value = getattr(self, name) if value is None else value
            if value == 0:
                return 0
            return max(self.floors.get(name, 1), int(round(value * f)))

        densify = Schedule(
            densify_from=at("densify_from"),
            densify_until=at("densify_until"),
            densify_every=at("densify_every"),
            opacity_reset_every=at("opacity_reset_every"),
            prune_big_after=at("prune_big_after"),
            prune_from=at("prune_from"),
            prune_every=at("prune_every"),
            opacity_reset_at=tuple(at("opacity_reset_at", s) for s in self.opacity_reset_at),
        )
        lr_end = {k: at("lr_end", v) for k, v in self.lr_end.items()} | dict(self.unscaled.get("lr_end") or {})
        return RunSchedule(
            iterations=total,
            sh_up_every=at("sh_up_every"),
            sh_up_at=tuple(at("sh_up_at", s) for s in self.sh_up_at),
            densify=densify,
            lr_start={k: at("lr_start", v) for k, v in self.lr_start.items()},
            lr_end=lr_end,
        )

    def lr_groups(self) -> set[str]:
        """Every learning-rate group the schedule names."""
        return set(self.lr_start) | set(self.lr_end) | set(self.unscaled.get("lr_end") or {})


@dataclass(frozen=True)
class RunSchedule:
    """A schedule in the run's own steps (``step``: steps taken before the current one)."""

    iterations: int
    sh_up_every: int
    sh_up_at: tuple[int, ...]
    densify: Schedule
    lr_start: dict[str, int]
    lr_end: dict[str, int]

    def sh_degree(self, step: int, max_degree: int) -> int:
        periodic = step // self.sh_up_every if self.sh_up_every else 0
        return min(max_degree, periodic + sum(step >= s for s in self.sh_up_at))

    def lr(self, group: str, step: int, lr_init: float, lr_final: float) -> float:
        """The rate of ``group`` at ``step``: 0 before its start, then log-linear to ``lr_final``
        at its end (the run's end unless ``lr_end`` names one), ``lr_final`` after."""
        start = self.lr_start.get(group, 0)
        return interval_lr(step, start, self.lr_end.get(group, self.iterations), lr_init, lr_final)


def interval_lr(step: int, start: int, end: int, lr_init: float, lr_final: float) -> float:
    """0 before ``start``; log-linear from ``lr_init`` at ``start`` to ``lr_final`` at ``end``.

    With ``start`` 0 this is 3DGS's ``get_expon_lr_func`` without its delay (every method
    here leaves ``lr_delay_steps`` at 0, so ``lr_delay_mult`` has no effect), ``end`` being
    its ``max_steps``; with a start it is GART's ``get_expon_lr_func_interval``, except that
    the rate holds ``lr_final`` after ``end`` where GART's returns 0 (its end is the run's).
    """
    if step < start or (lr_init == 0.0 and lr_final == 0.0):
        return 0.0
    if lr_init == lr_final:
        return lr_init
    t = min(max((step - start) / max(end - start, 1), 0.0), 1.0)
    return math.exp(math.log(lr_init) * (1 - t) + math.log(lr_final) * t)
