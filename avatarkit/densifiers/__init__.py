"""Densifier registry and its built-in entries."""

from avatarkit.densifiers import adc, anisotropic, binding_aware, kl, mcmc, region_error  # noqa: F401  (registers)
from avatarkit.densifiers.base import DENSIFIERS, Densifier, Schedule, StepContext

__all__ = ["DENSIFIERS", "Densifier", "Schedule", "StepContext"]
