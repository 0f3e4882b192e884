"""Where avatarkit keeps what is slow to build: one user cache folder it owns."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir(*parts: str) -> Path:
    """The cache folder (``$AVATARKIT_CACHE`` or ``~/.cache/avatarkit``), created on demand.

    Args:
        parts: sub-folders below the cache root.
    """
    root = Path(os.environ.get("AVATARKIT_CACHE", Path.home() / ".cache" / "avatarkit"))
    path = root.joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path
