"""Training schedules stated in a paper's iterations, scaled to the run's length by one knob."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from avatarkit.densifiers.base import Schedule


@dataclass(frozen=True)
class PaperSchedule:
    """Iteration numbers as the paper's code uses them.

    A run of ``iterations`` steps multiplies every number here by
    ``iterations / paper_iterations``; intervals are then floored by ``floors`` so that a
    short run does not densify or raise the SH degree every few steps.
    """

    paper_iterations: int = 30000
    densify_from: int = 500
    densify_until: int = 15000
    densify_every: int = 100
    opacity_reset_every: int = 3000  # 0: never
    prune_big_after: int = 3000
    sh_up_every: int = 1000
    floors: dict[str, int] = field(default_factory=dict)

    def scaled(self, iterations: int | None) -> "RunSchedule":
        total = iterations or self.paper_iterations
        f = total / self.paper_iterations

        def at(name: str) -> int:
            value = getattr(self, name)
            if value == 0:
                return 0
            return max(self.floors.get(name, 1), int(round(value * f)))

        densify = Schedule(
            densify_from=at("densify_from"),
            densify_until=at("densify_until"),
            densify_every=at("densify_every"),
            opacity_reset_every=at("opacity_reset_every"),
            prune_big_after=at("prune_big_after"),
        )
        return RunSchedule(iterations=total, sh_up_every=at("sh_up_every"), densify=densify)


@dataclass(frozen=True)
class RunSchedule:
    iterations: int
    sh_up_every: int
    densify: Schedule

    def sh_degree(self, step: int, max_degree: int) -> int:
        return min(max_degree, step // max(self.sh_up_every, 1))


def exponential_lr(step: int, total: int, lr_init: float, lr_final: float) -> float:
    """Log-linear interpolation from ``lr_init`` at step 0 to ``lr_final`` at ``total`` (3DGS)."""
    t = min(max(step / max(total, 1), 0.0), 1.0)
    return math.exp(math.log(lr_init) * (1 - t) + math.log(lr_final) * t)
