"""HUGS's densifier: 3DGS ADC in which only anisotropic Gaussians split, under a cap on the
count, without opacity resets.

A big high-gradient Gaussian splits only if one of its scales is at least ``anisotropy`` ×
the median of its own three (HUGS: (s − median)/median ≥ 1); a big isotropic one is left
as it is. Clones are unchanged. HUGS's code checks its cap only before densifying (it may
overshoot by one round); here the growth of each densification is trimmed, highest
gradients first, so the count never exceeds ``max_gaussians``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from torch import Tensor

from avatarkit.densifiers.adc import ADC
from avatarkit.densifiers.base import DENSIFIERS, StepContext


@DENSIFIERS.register("anisotropic")
class Anisotropic(ADC):
    @dataclass(frozen=True)
    class Config(ADC.Config):
        reset_opacity: float = 0.0  # HUGS resets no human opacity
        max_gaussians: int = 524288
        anisotropy: float = 2.0  # split only if max scale ≥ this × the median of its three
        extent: float = 1.0  # human.densify_extent: size thresholds in metres, not the camera extent

    def _select(self, ctx: StepContext, grads: Tensor, big: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        clone, split, priority = super()._select(ctx, grads, big)
        log_scales = ctx.attributes["scales"]  # [N, 3], decoded where the deformer decodes them
        median = log_scales.median(-1).values  # [N]; exp is monotonic, so the median commutes
        # A tolerance of 1e-6 in log space, so that exactly 2x counts despite rounding.
        elongated = log_scales.amax(-1) - median >= math.log(self.cfg.anisotropy) - 1e-6  # [N]
        return clone, split & elongated, priority
