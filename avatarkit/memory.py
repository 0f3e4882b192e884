"""Memory estimates made before large allocations, so a run that cannot fit is refused up front."""

from __future__ import annotations

import os

from avatarkit.errors import AvatarkitError

#: Share of the available memory a single estimate may claim.
HEADROOM = 0.8


def available_bytes() -> int:
    """Memory the system can still give this process (MemAvailable where Linux reports it)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def _human(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1024 or unit == "TB":
            return f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError


def require(nbytes: float, what: str, knob: str) -> None:
    """Refuses ``what`` when its estimate exceeds the memory available.

    Args:
        nbytes: the estimate in bytes.
        what: what would be allocated, for the message.
        knob: the setting that lowers it, for the message.
    """
    avail = available_bytes()
    if nbytes > HEADROOM * avail:
        raise AvatarkitError(
            f"{what} needs about {_human(nbytes)}, more than the {_human(avail)} available; lower {knob}"
        )


def gaussian_state_bytes(n: int, sh_degree: int) -> int:
    """Parameters, gradients and two Adam moments of ``n`` float32 Gaussians."""
    floats = 3 + 4 + 3 + 1 + 3 * (sh_degree + 1) ** 2
    return n * floats * 4 * 4


def rasterizer_bytes(n: int, width: int, height: int, channels: int = 3, tile: int = 16) -> int:
    """Working set of one render and its backward: per-Gaussian projection tensors (with their
    gradients), tile intersections (a few per Gaussian at avatar scales) and per-pixel buffers."""
    per_gaussian = 2 * 40 * 4
    per_intersection = 16
    intersections = 8 * n + (width // tile + 1) * (height // tile + 1)
    per_pixel = 2 * (channels + 3) * 4
    return n * per_gaussian + intersections * per_intersection + width * height * per_pixel
