"""The one range check of settings: a wrong value fails naming its key, the value and the
accepted range, before anything is built from it."""

from __future__ import annotations

import math
from typing import Any

from avatarkit.errors import AvatarkitError


def check_range(key: str, value: Any, low: float | None = None, high: float | None = None, *,
                integer: bool = False, open_low: bool = False, open_high: bool = False, optional: bool = False,
                why: str = "") -> None:  # fmt: skip
    """Refuses ``value`` unless it is a finite number (an integer with ``integer``) in the range.

    Args:
        key: the setting's name in messages (``train.sh_degree``).
        value: what arrived.
        low, high: the bounds, None for none; inclusive unless ``open_low`` / ``open_high``.
        integer: integers only (booleans are never numbers here).
        optional: None is accepted too.
        why: a reason appended to the range (``torch.multinomial's limit``).

    Raises:
        AvatarkitError: ``"{key} must be an integer in 1..8, got 0"`` and the like.
    """
    if optional and value is None:
        return
    kinds = (int,) if integer else (int, float)
    ok = isinstance(value, kinds) and not isinstance(value, bool) and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if open_low else value >= low
    if ok and high is not None:
        ok = value < high if open_high else value <= high
    if not ok:
        accepted = describe(low, high, integer, open_low, open_high) + (f" ({why})" if why else "")
        raise AvatarkitError(f"{key} must be {accepted}{' or null' if optional else ''}, got {value!r}")


def describe(low: float | None, high: float | None, integer: bool, open_low: bool, open_high: bool) -> str:
    """The accepted values in words: ``an integer in 0..3``, ``a number in (0, 16]``, ``a number >= 0``."""
    kind = "an integer" if integer else "a number"
    if low is None and high is None:
        return "an integer" if integer else "a finite number"
    if high is None:
        return f"{kind} {'>' if open_low else '>='} {low}"
    if low is None:
        return f"{kind} {'<' if open_high else '<='} {high}"
    if integer and not (open_low or open_high):
        return f"{kind} in {low}..{high}"
    return f"{kind} in {'(' if open_low else '['}{low}, {high}{')' if open_high else ']'}"


#: Full fields of view a pinhole camera may have, in degrees: below the first it is a
#: telescope (a focal length read in the wrong unit), above the second no pinhole model holds.
FOV_LIMITS = (0.5, 170.0)


def check_intrinsics(K: Any, width: int, height: int, where: str, key: str = "K") -> None:
    """Refuses camera intrinsics that render nothing, a mirrored image or an implausible lens.

    Args:
        K: OpenCV intrinsics. [3, 3]
        width, height: the image size in pixels.
        where: the file (and camera), for messages.
        key: the key K came from.
    """
    import numpy as np

    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise AvatarkitError(f"{where}: '{key}' must be a finite 3x3 matrix, got {K.tolist()!r:.120}")
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    if not (fx > 0 and fy > 0):
        raise AvatarkitError(f"{where}: '{key}' focal lengths must be positive, got fx={fx:g}, fy={fy:g} "
                             "(zero renders nothing, a negative one mirrors the image)")  # fmt: skip
    if K[1, 0] != 0 or list(K[2]) != [0.0, 0.0, 1.0]:
        raise AvatarkitError(f"{where}: '{key}' must be a pinhole matrix (K[1][0] = 0, last row [0, 0, 1]), "
                             f"got {K.tolist()}")  # fmt: skip
    fov = [math.degrees(2 * math.atan(0.5 * size / f)) for size, f in ((width, fx), (height, fy))]
    low, high = FOV_LIMITS
    if not all(low <= a <= high for a in fov):
        raise AvatarkitError(f"{where}: '{key}' gives a {fov[0]:.3g}° × {fov[1]:.3g}° field of view for "
                             f"{width}x{height} pixels (fx={fx:g}, fy={fy:g}); expected {low:g}°..{high:g}°")  # fmt: skip
    if not (-width <= cx <= 2 * width and -height <= cy <= 2 * height):
        raise AvatarkitError(f"{where}: '{key}' principal point ({cx:g}, {cy:g}) lies more than an image size "
                             f"outside the {width}x{height} image")  # fmt: skip
