"""Body models: SMPL, FLAME, Anny and a learned cage, behind one registry.

``build("flame", model_path=...)`` builds an entry smplx-style; Hydra configs use
``BODY_MODELS.build({"name": "flame", "model_path": ...})``.
"""

from __future__ import annotations

from typing import Any

from avatarkit.body_models.base import BODY_MODELS, BodyModel, BodyModelOutput
from avatarkit.body_models import anny, cage, flame, smpl  # noqa: F401  (register the entries)


def build(name: str, **kwargs: Any) -> BodyModel:
    """Builds the body model registered as ``name`` from keyword settings.

    Args:
        name: registry name (``flame``, ``smpl``, ``anny``, ``cage``).
        kwargs: fields of that entry's ``Config``.
    """
    return BODY_MODELS.build({"name": name, **kwargs})


__all__ = ["BODY_MODELS", "BodyModel", "BodyModelOutput", "build"]
