"""Body models: SMPL, FLAME, Anny and a learned cage, behind one registry.

``build("flame", model_path=...)`` builds an entry smplx-style; Hydra configs use
``BODY_MODELS.build({"name": "flame", "model_path": ...})``.
"""

from __future__ import annotations

from typing import Any, Mapping

from avatarkit.body_models.base import BODY_MODELS, BodyModel, BodyModelOutput, BodyParameter
from avatarkit.body_models import anny, cage, flame, smpl  # noqa: F401  (register the entries)
from avatarkit.errors import AvatarkitError


def build(name: str, **kwargs: Any) -> BodyModel:
    """Builds the body model registered as ``name`` from keyword settings.

    Args:
        name: registry name (``flame``, ``smpl``, ``anny``, ``cage``).
        kwargs: fields of that entry's ``Config``.
    """
    return BODY_MODELS.build({"name": name, **kwargs})


def named_body_config(cfg: Mapping[str, Any], body_kind: str) -> dict[str, Any]:
    """``cfg`` with ``name: auto`` replaced by the dataset's kind (``flame`` or ``smpl``).

    Args:
        cfg: the ``body_model`` config (with ``name``).
        body_kind: the dataset's ``body_kind``.
    """
    cfg = dict(cfg)
    if "name" not in cfg:
        raise AvatarkitError(f"body_model config has no 'name'; registered: auto, {', '.join(BODY_MODELS.names())}")
    if cfg["name"] == "auto":
        cfg["name"] = body_kind
    return cfg


def resolve_body_config(cfg: Mapping[str, Any], data: Any) -> dict[str, Any]:
    """A run's ``body_model`` config made concrete for its dataset.

    ``name: auto`` becomes the dataset's kind (:func:`named_body_config`). Then each entry
    decides (``BodyModel.for_dataset``): ``model_path`` defaults to the file the dataset
    ships, ``anny``'s ``params: auto`` and the ``cage``'s ``source: auto`` become the
    dataset's kind.

    Args:
        cfg: the ``body_model`` config (with ``name``).
        data: the dataset; its ``body_kind`` and ``body_model_path`` are read.
    """
    cfg = named_body_config(cfg, data.body_kind)
    return BODY_MODELS.get(cfg["name"]).for_dataset(cfg, data.body_kind, data.body_model_path)


__all__ = ["BODY_MODELS", "BodyModel", "BodyModelOutput", "BodyParameter", "build", "named_body_config", "resolve_body_config"]
