"""Densifiers: grow, split and prune the Gaussian set during training."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Callable

from torch import Tensor

from avatarkit.deformers.base import Deformer
from avatarkit.errors import AvatarkitError
from avatarkit.gaussians import GaussianSet
from avatarkit.registry import Registry


@dataclass
class Schedule:
    """When densification acts, in training steps taken (already scaled to the run's length).

    Every official code densifies when ``densify_from < step < densify_until`` and
    ``step % densify_every == 0`` (strictly after ``densify_from``). Pruning goes with
    densification unless ``prune_every`` is set: then it follows its own clock,
    ``prune_from < step`` and ``step % prune_every == 0``, with no end (GART).
    """

    densify_from: int
    densify_until: int
    densify_every: int
    opacity_reset_every: int  # 0: never
    prune_big_after: int  # screen/world-size pruning after this step
    prune_from: int = 0
    prune_every: int = 0  # 0: prune only when densifying
    opacity_reset_at: tuple[int, ...] = ()  # further resets after exactly these steps (GART)

    def densifies(self, step: int) -> bool:
        return self.densify_from < step < self.densify_until and step % self.densify_every == 0

    def prunes(self, step: int) -> bool:
        if not self.prune_every:
            return self.densifies(step)
        return self.prune_from < step and step % self.prune_every == 0

    def resets_opacity(self, step: int) -> bool:
        periodic = bool(self.opacity_reset_every) and step % self.opacity_reset_every == 0 and step < self.densify_until
        return periodic or step in self.opacity_reset_at


@dataclass
class StepContext:
    """What a densifier sees after each backward pass.

    Args:
        step: the step just taken (1-based).
        gaussians: the trainable set, whose optimiser the densifier edits through it.
        means2d: screen-space means of the render, with ``.grad`` filled. [C, N, 2]
        radii: screen radii in pixels, 0 where culled. [C, N, 2]
        world_scales_of: returns the activated world-space scales of the rendered Gaussians,
            read as :attr:`world_scales`.
        width, height: image size of the render.
        extent: scene radius (3DGS's camera extent) that size thresholds are relative to.
        schedule: when to act.
        deformer: the avatar's deformer, for body-relative rules (see the properties); None
            in unit tests of the rules that need no body.
        error: per-pixel L1 error of the render, detached. [H, W]
    """

    step: int
    gaussians: GaussianSet
    means2d: Tensor
    radii: Tensor
    world_scales_of: Callable[[], Tensor]
    width: int
    height: int
    extent: float
    schedule: Schedule
    deformer: Deformer | None = None
    error: Tensor | None = None

    @cached_property
    def world_scales(self) -> Tensor:
        """Activated world-space scales of the rendered Gaussians, computed on first use: for
        posed covariances that is an eigendecomposition per Gaussian (5 % of a GauHuman step),
        which ADC-style densifiers need on densification steps only. [N, 3]"""
        return self.world_scales_of()

    @cached_property
    def attributes(self) -> dict[str, Tensor]:
        """Every per-Gaussian tensor of the set as this step found it, detached: the stored ones
        and, where the deformer decodes attributes (HUGS's triplane), the decoded quaternions,
        log-scales, opacity logits and SH beside them (:meth:`Deformer.attributes`). [N, ...]"""
        return self.gaussians.tensors() if self.deformer is None else self.deformer.attributes(self.gaussians)

    @property
    def canonical_vertices(self) -> Tensor | None:
        """The body mesh in the space of ``gaussians["means"]``; None for face-local Gaussians
        or without a deformer. [V, 3]"""
        return None if self.deformer is None else self.deformer.canonical_vertices()

    @property
    def anchors(self) -> Tensor:
        """The body vertex each Gaussian belongs to (parent face's first vertex, or nearest). [N] long"""
        return self.deformer.anchors(self.gaussians)

    @property
    def vertex_regions(self) -> Tensor | None:
        """Region label of every body vertex (``body_models.regions.REGIONS``), or None. [V] long"""
        return None if self.deformer is None else self.deformer.body.vertex_regions


class Densifier(ABC):
    """Adaptive density control. One fixed hook, so no caller branches on the type."""

    Config: Any

    def __init__(self, cfg: Any):
        self.cfg = cfg

    @abstractmethod
    def step_post_backward(self, ctx: StepContext) -> None:
        """Accumulates statistics and, on schedule, edits ``ctx.gaussians`` in place."""

    def check(self, gaussians: GaussianSet) -> None:
        """Refuses, before training starts, Gaussians this densifier cannot edit."""
        del gaussians

    def regularisers(self, gaussians: GaussianSet) -> dict[str, Tensor]:
        """The densifier's own weighted loss terms for one step (e.g. MCMC's opacity and
        scale terms); empty where it has none."""
        del gaussians
        return {}

    def state_dict(self) -> dict[str, Any]:
        """Statistics needed to resume exactly."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        del state


def require_stored(gaussians: GaussianSet, names: tuple[str, ...], what: str) -> None:
    """Refuses a set that does not store ``names`` as parameters (its deformer decodes them).

    Args:
        what: the rule that edits them, for the message ("densifier 'mcmc' relocates ...").
    """
    missing = [n for n in names if n not in gaussians.params]
    if missing:
        raise AvatarkitError(f"{what}, but the deformer decodes {missing} instead of storing them (HUGS's "
                             "triplane); use densifier=hugs, or deformer=hugs_per_gaussian")  # fmt: skip


DENSIFIERS: Registry[Densifier] = Registry("densifier", Densifier)
