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
