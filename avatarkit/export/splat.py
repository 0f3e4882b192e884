"""The antimatter15 ``.splat`` layout: 32 bytes a Gaussian, no view-dependent colour.

Each record is position (3 × float32), linear scale (3 × float32), RGBA (4 × uint8: the SH
DC colour and the activated opacity, × 255) and the rotation (4 × uint8: the unit wxyz
quaternion as q·128 + 128), the bytes rounded to the nearest step. Records are sorted
largest first by scale_0·scale_1·scale_2 · opacity, the order antimatter15's converter
writes and its viewer streams.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from avatarkit.atomic import write_bytes
from avatarkit.errors import AvatarkitError
from avatarkit.export.bake import bake
from avatarkit.gaussians import SH_C0, Gaussians

#: One record: what the viewer's parser reads at fixed offsets.
RECORD = np.dtype([("position", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rot", "u1", 4)])
assert RECORD.itemsize == 32


def encode_splat(gs: Gaussians, sh_degree: int) -> np.ndarray:
    """Baked, quantised and sorted records of world-space Gaussians.

    Args:
        gs: world-space Gaussians of one frame. [N, ·]
        sh_degree: the avatar's SH degree (only the DC term is kept).

    Returns:
        Records, sorted. [N] of :data:`RECORD`
    """
    baked = bake(gs, sh_degree).gaussians
    means = baked.means.double().cpu().numpy()  # [N, 3]
    scales = baked.scales.double().cpu().numpy()  # [N, 3]
    opac = baked.opacities.double().cpu().numpy()  # [N]
    rgb = 0.5 + SH_C0 * baked.sh[:, 0].double().cpu().numpy()  # [N, 3]
    q = baked.quats.double().cpu().numpy()
    q = q / np.linalg.norm(q, axis=1, keepdims=True).clip(1e-12)  # [N, 4]
    for name, value in (("position", means), ("scale", scales), ("opacity", opac), ("colour", rgb), ("rotation", q)):
        if not np.isfinite(value).all():
            raise AvatarkitError(f".splat export: {name} of some Gaussians is NaN/Inf; nothing written")
    records = np.empty(len(means), RECORD)
    records["position"] = means
    records["scale"] = scales
    records["rgba"] = quantise(np.concatenate([rgb, opac[:, None]], 1) * 255)
    records["rot"] = quantise(q * 128 + 128)
    order = np.argsort(-(scales.prod(1) * opac), kind="stable")
    return records[order]


def quantise(values: np.ndarray) -> np.ndarray:
    """Nearest uint8, clipped to 0..255 (a plain cast would truncate: a -0.5 step bias)."""
    return np.clip(np.rint(values), 0, 255).astype(np.uint8)


def write_splat(path: Path, gs: Gaussians, sh_degree: int) -> int:
    """Writes a ``.splat`` file; returns how many Gaussians were written."""
    records = encode_splat(gs, sh_degree)
    write_bytes(Path(path), records.tobytes())
    return len(records)
