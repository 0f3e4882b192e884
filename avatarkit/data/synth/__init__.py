"""Synthetic subjects: body models posed, textured and rendered by a mesh rasterizer.

``make_subject`` writes one in the nersemble layout, ``write_layout`` a body in the
peoplesnapshot, zjumocap or colmap layout (or a raw ``capture`` for preprocessing); the
``synth`` dataset format makes one into the cache on first use. ``synth_main`` backs
``avatarkit synth``.
"""

from __future__ import annotations

import time
from pathlib import Path

from avatarkit.atomic import new_folder
from avatarkit.data.synth.format import SynthFormat, SynthSpec, cached_subject
from avatarkit.data.synth.subject import make_subject
from avatarkit.errors import AvatarkitError


def synth_main(
    kind: str | None = None,
    out: str | Path | None = None,
    seed: int = 0,
    resolution: int = 128,
    n_cameras: int | None = None,
    n_frames: int | None = None,
    variant: str = "default",
    layout: str = "nersemble",
) -> Path:
    """Generates a subject into ``out`` (or into the cache when None) and says where.

    Args:
        kind: "head" or "body"; None: "head" for the nersemble layout, "body" for the others.
        out: target folder; None uses the cache folder the ``synth`` format reads.
        seed: makes shape, motion and appearance.
        resolution: image width and height.
        n_cameras: cameras in the ring (None: per-kind default).
        n_frames: timesteps (None: 32).
        variant: "default" or "procedural" body model.
        layout: "nersemble" (heads or bodies), or for bodies "peoplesnapshot",
            "zjumocap", "colmap" or "capture" (raw footage for ``avatarkit preprocess``).

    Returns:
        The subject folder.
    """
    start = time.perf_counter()
    if layout != "nersemble":
        from avatarkit.data.synth.layouts import LAYOUTS, write_layout

        if layout not in LAYOUTS:
            raise AvatarkitError(f"synth layout '{layout}': expected one of {list(LAYOUTS)}")
        if kind not in (None, "body"):
            raise AvatarkitError(f"synth layout '{layout}' holds SMPL bodies; use kind=body (heads: layout=nersemble)")
        if out is None:
            raise AvatarkitError(f"synth layout '{layout}' needs out=DIR")
        with new_folder(Path(out)) as tmp:  # a failed run leaves no half-written subject
            write_layout(tmp, layout, seed, resolution, n_cameras, n_frames, variant)
        path = Path(out)
        print(f"synthetic body in the {layout} layout in {path} ({time.perf_counter() - start:.1f} s)")
        return path
    kind = kind or "head"
    if out is None:
        path = cached_subject(SynthSpec(kind, seed, resolution, n_cameras, n_frames, variant))
    else:
        with new_folder(Path(out)) as tmp:
            make_subject(tmp, kind, seed, resolution, n_cameras, n_frames, variant)
        path = Path(out)
    print(f"synthetic {kind} subject in {path} ({time.perf_counter() - start:.1f} s)")
    return path


__all__ = ["SynthFormat", "SynthSpec", "cached_subject", "make_subject", "synth_main"]
