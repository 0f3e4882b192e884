"""``avatarkit list``: every registry and its entries."""

from __future__ import annotations

import sys

from avatarkit import registry


def main() -> None:
    if len(sys.argv) > 1:
        raise ValueError(f"'avatarkit list' takes no arguments, got {sys.argv[1:]}")
    registry.load_all()
    for kind, reg in sorted(registry.ALL.items()):
        print(f"{kind}:")
        for name in reg.names():
            cls = reg.get(name)
            doc = (cls.__doc__ or "").strip().splitlines()
            print(f"  {name:<18} {cls.__module__}.{cls.__qualname__}" + (f"  {doc[0]}" if doc else ""))
