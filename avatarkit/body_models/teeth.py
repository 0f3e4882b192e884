"""Teeth for FLAME (the ``teeth`` option), in the spirit of GaussianAvatars' extension.

FLAME has no teeth, so an open mouth shows the back of the head. Two small procedural
arches are placed behind the lips: the upper one skinned to the neck joint (it moves
with the skull), the lower one to the jaw. They follow the mouth under shape (the mean
shape displacement of the lips) and have no expression or pose correctives.
"""

from __future__ import annotations

import numpy as np

from avatarkit.body_models.regions import REGIONS, REGIONS_KEY

SEGMENTS = 16  # segments along each arch
HEIGHT, THICKNESS, GAP = 0.009, 0.006, 0.0015  # metres


def mouth_vertices(data: dict) -> np.ndarray:
    """Indices of the lip vertices: labelled ones, else the front of the jaw's blend zone."""
    if REGIONS_KEY in data and (np.asarray(data[REGIONS_KEY]) == REGIONS["lips"]).any():
        return np.flatnonzero(np.asarray(data[REGIONS_KEY]) == REGIONS["lips"])
    jaw = data["weights"][:, 2]
    blend = np.flatnonzero((jaw > 0.2) & (jaw < 0.8))
    z = data["v_template"][blend, 2]
    return blend[z >= np.quantile(z, 0.85)]


def arch(centre: np.ndarray, half_width: float, top: float, bottom: float) -> tuple[np.ndarray, np.ndarray]:
    """A U-shaped band of teeth opening backwards: vertices [4(S+1), 3], faces [8S, 3]."""
    angle = np.linspace(-0.45 * np.pi, 0.45 * np.pi, SEGMENTS + 1)
    depth = 0.8 * half_width
    ring = []
    for r in (0.0, THICKNESS):  # outer then inner surface
        x = (half_width - r) * np.sin(angle)
        z = (depth - r) * (np.cos(angle) - 1)
        for y in (top, bottom):
            ring.append(np.stack([x, np.full_like(x, y), z], -1))
    v = centre + np.stack(ring, 1).reshape(-1, 3)  # [(S+1)*4, 3]: per station outer-top, outer-bottom, inner-top, inner-bottom
    s = np.arange(SEGMENTS)[:, None] * 4
    loops = [(0, 1), (1, 3), (3, 2), (2, 0)]  # the four sides of the cross-section
    quads = np.concatenate([np.concatenate([s + a, s + 4 + a, s + 4 + b, s + b], 1) for a, b in loops])
    f = np.concatenate([quads[:, [0, 2, 1]], quads[:, [0, 3, 2]]])  # outward-facing
    return v, f


def add_teeth(data: dict, shapedirs: np.ndarray, num_shape: int) -> tuple[dict, np.ndarray]:
    """Appends upper and lower teeth to FLAME arrays.

    Args:
        data: the file's arrays (``v_template``, ``f``, ``weights``, ``posedirs``, ``J_regressor``).
        shapedirs: all blendshapes, shape then expression. [V, 3, C]
        num_shape: how many of them are shape components.

    Returns:
        New arrays and blendshapes including the teeth vertices.
    """
    lips = mouth_vertices(data)
    v = data["v_template"]
    centre = v[lips].mean(0) - [0.0, 0.0, 0.004]
    half = 0.42 * (v[lips, 0].max() - v[lips, 0].min())
    upper_v, upper_f = arch(centre, half, GAP + HEIGHT, GAP)
    lower_v, lower_f = arch(centre, half, -GAP, -GAP - HEIGHT)
    V, n_up = len(v), len(upper_v)
    teeth_v = np.concatenate([upper_v, lower_v])
    weights = np.zeros((len(teeth_v), data["weights"].shape[1]))
    weights[:n_up, 1] = 1.0  # neck: moves with the skull
    weights[n_up:, 2] = 1.0  # jaw
    dirs = np.zeros((len(teeth_v), 3, shapedirs.shape[-1]))
    dirs[..., :num_shape] = shapedirs[lips, :, :num_shape].mean(0)
    out = dict(data)
    out["v_template"] = np.concatenate([v, teeth_v])
    out["f"] = np.concatenate([data["f"], upper_f + V, lower_f + V + n_up])
    out["weights"] = np.concatenate([data["weights"], weights])
    out["posedirs"] = np.concatenate([data["posedirs"], np.zeros((len(teeth_v),) + data["posedirs"].shape[1:])])
    out["J_regressor"] = np.concatenate([data["J_regressor"], np.zeros((data["J_regressor"].shape[0], len(teeth_v)))], 1)
    if REGIONS_KEY in data:
        out[REGIONS_KEY] = np.concatenate([data[REGIONS_KEY], np.full(len(teeth_v), REGIONS["teeth"])])
    return out, np.concatenate([shapedirs, dirs])
