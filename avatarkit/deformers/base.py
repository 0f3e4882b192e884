"""Deformers: move a method's canonical Gaussians into the pose of one frame."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

from torch import Tensor, nn

from avatarkit.body_models.base import BodyModel, BodyModelOutput
from avatarkit.gaussians import Gaussians, GaussianSet
from avatarkit.registry import Registry


class Deformer(nn.Module, ABC):
    """Places and poses Gaussians on a body model.

    A deformer owns how Gaussians are attached (its :meth:`initial` placement and the
    per-Gaussian attributes it needs, such as a parent face) and how a posed body moves
    them (:meth:`forward`). It may hold trainable networks of its own (``nn.Module``).

    Args:
        cfg: the entry's ``Config``.
        body: the body model whose output drives the Gaussians.
    """

    Config: Any
    #: Default learning rates of the deformer's own networks, by parameter-name prefix;
    #: ``lr.extra`` in the run config overrides them.
    learning_rates: dict[str, float] = {}

    def __init__(self, cfg: Any, body: BodyModel):
        super().__init__()
        self.cfg = cfg
        self.body = body

    def prepare(self, shape: dict[str, Tensor]) -> None:
        """Builds what depends on the subject's shape (a canonical body, networks sized by it).

        Called once before :meth:`initial` when training starts, and before loading a
        checkpoint's state when a run is rebuilt, so both see the same modules.

        Args:
            shape: the subject's shape arguments of the body model (``betas``), batch 1.
        """
        del shape

    @abstractmethod
    def initial(self, rest: BodyModelOutput, sh_degree: int) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """Initial Gaussians for a body at rest.

        Args:
            rest: the body model's output at the rest pose (batch 1).
            sh_degree: largest SH degree the method trains.

        Returns:
            (params, attrs) for :class:`GaussianSet`: ``means`` [N, 3], ``quats`` [N, 4],
            ``scales`` [N, 3] (log), ``opacities`` [N, 1] (logit), ``sh_dc`` [N, 1, 3],
            ``sh_rest`` [N, (d+1)²-1, 3]; attrs are the deformer's own (may be empty).
        """

    def fit(self, gaussians: GaussianSet, scale: float, stop: Callable[[], bool]) -> bool:
        """Fits what the deformer learns before training (HUGS's heads), once, after the run's
        checks and on its device; most deformers have nothing to fit.

        Args:
            gaussians: :meth:`initial`'s set, which the fit may edit in place.
            scale: the run's length over the official one (``schedule.paper_iterations``): a
                fit stated in the official code's steps takes that many times as many, as
                every other step count of a shortened run does.
            stop: asked between the fit's steps; once it answers True the fit ends early.

        Returns:
            True when fitted; False when ``stop`` ended it, the deformer and ``gaussians``
            then left as they were before the call (a stopped run saves them unfitted, and
            its resume fits from the start: the same result as an uninterrupted run).
        """
        del gaussians, scale, stop
        return True

    @abstractmethod
    def forward(self, gaussians: GaussianSet, posed: BodyModelOutput) -> Gaussians:
        """World-space Gaussians of one frame.

        Args:
            gaussians: the trainable set; keeps N and order.
            posed: the body model's output for the frame (batch 1).

        Returns:
            Activated world-space Gaussians. [N, ·]
        """


    def regularisers(self, gaussians: GaussianSet, posed: BodyModelOutput, visible: Tensor) -> dict[str, Tensor]:
        """The deformer's own weighted loss terms for one step (weights in its ``Config``).

        Args:
            gaussians: the trainable set.
            posed: the body model's output for the step's frame (batch 1).
            visible: Gaussians seen in the step's render. [N] bool

        Returns:
            Scalar terms by name; empty where the deformer has none.
        """
        del gaussians, posed, visible
        return {}

    def attributes(self, gaussians: GaussianSet) -> dict[str, Tensor]:
        """Every per-Gaussian tensor the densifiers and exports read, detached, in the space
        the Gaussians are stored in and in :meth:`initial`'s conventions (log-scales, opacity
        logits): the set's own tensors, or, for a deformer that decodes attributes from a
        field (HUGS's triplane), the decoded ones beside the stored. [N, ...] each"""
        return gaussians.tensors()

    def canonical_vertices(self) -> Tensor | None:
        """The body mesh in the space of ``gaussians["means"]``, or None (face-local). [V, 3]"""
        return None

    @abstractmethod
    def anchors(self, gaussians: GaussianSet) -> Tensor:
        """The body vertex each Gaussian belongs to. [N] long"""


DEFORMERS: Registry[Deformer] = Registry("deformer", Deformer)
