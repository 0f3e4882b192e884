"""Deformer registry and its built-in entries."""

from avatarkit.deformers import lbs, tet_cage, triangle_binding, trimlp  # noqa: F401  (registers)
from avatarkit.deformers.base import DEFORMERS, Deformer

__all__ = ["DEFORMERS", "Deformer"]
