"""Procedural SMPL-layout body: capsules along the 24 SMPL bones, in a T-pose.

Metres, y up, the body faces +z, the subject's left at +x. Each capsule is skinned to the
joint that moves it, blended with its neighbours near the ends; the trunk blends over
the spine joints by height. Blendshapes are smooth synthetic fields.
"""

from __future__ import annotations

import numpy as np

from avatarkit.body_models.files.anny import fit_regressor
from avatarkit.body_models.files.procedural import smooth_fields, smoothstep
from avatarkit.body_models.regions import REGIONS

JOINTS = np.array([
    [0.0, 0.0, 0.0], [0.09, -0.08, 0.0], [-0.09, -0.08, 0.0], [0.0, 0.11, -0.01],
    [0.10, -0.48, 0.01], [-0.10, -0.48, 0.01], [0.0, 0.24, 0.0], [0.10, -0.88, -0.03],
    [-0.10, -0.88, -0.03], [0.0, 0.30, 0.01], [0.11, -0.94, 0.10], [-0.11, -0.94, 0.10],
    [0.0, 0.52, -0.01], [0.07, 0.43, 0.0], [-0.07, 0.43, 0.0], [0.0, 0.60, 0.03],
    [0.17, 0.45, -0.01], [-0.17, 0.45, -0.01], [0.43, 0.45, -0.03], [-0.43, 0.45, -0.03],
    [0.67, 0.45, -0.02], [-0.67, 0.45, -0.02], [0.75, 0.45, -0.02], [-0.75, 0.45, -0.02],
])  # fmt: skip
PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
AROUND, TUBE_RINGS, CAP_RINGS = 12, 6, 3


def _limbs() -> list[tuple[int, np.ndarray, np.ndarray, float, float, int]]:
    """(owner joint, start, end, start radius, end radius, joint blended in at the end or -1)."""
    J = JOINTS
    limbs = []
    for s in (0, 1):  # left then right
        x = 1 if s == 0 else -1
        hip, knee, ankle, foot = 1 + s, 4 + s, 7 + s, 10 + s
        collar, shoulder, elbow, wrist, hand = 13 + s, 16 + s, 18 + s, 20 + s, 22 + s
        limbs += [
            (hip, J[hip], J[knee], 0.075, 0.055, knee), (knee, J[knee], J[ankle], 0.05, 0.035, ankle),
            (ankle, J[ankle], J[foot], 0.04, 0.035, foot), (foot, J[foot], J[foot] + [0, 0, 0.06], 0.03, 0.025, -1),
            (collar, J[collar], J[shoulder], 0.05, 0.05, shoulder),
            (shoulder, J[shoulder], J[elbow], 0.048, 0.04, elbow), (elbow, J[elbow], J[wrist], 0.038, 0.03, wrist),
            (wrist, J[wrist], J[hand], 0.03, 0.028, hand), (hand, J[hand], J[hand] + [x * 0.08, 0, 0], 0.025, 0.02, -1),
        ]  # fmt: skip
    limbs += [(12, J[12], J[15], 0.05, 0.05, 15), (15, J[15] + [0, 0.08, -0.01], J[15] + [0, 0.08, -0.01], 0.1, 0.1, -1)]
    return limbs


def capsule(a: np.ndarray, b: np.ndarray, r0: float, r1: float, squash: float = 1.0):
    """A capsule from ``a`` to ``b``: vertices [V,3], faces [F,3], axis parameter t [V], axis points [V,3]."""
    axis = b - a
    length = np.linalg.norm(axis)
    d = axis / length if length > 0 else np.array([0.0, 1.0, 0.0])
    u = np.cross(d, [0.0, 0.0, 1.0] if abs(d[2]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(d, u)
    ang = np.linspace(0, np.pi / 2, CAP_RINGS + 1)[1:]
    # (offset along the axis, ring radius) from the start pole to the end pole
    rings = [(-r0 * np.cos(a_), r0 * np.sin(a_)) for a_ in ang]
    rings += [(t * length, r0 + (r1 - r0) * t) for t in np.linspace(0, 1, TUBE_RINGS)[1:-1]]
    rings += [(length + r1 * np.cos(a_), r1 * np.sin(a_)) for a_ in ang[::-1]]
    beta = np.linspace(0, 2 * np.pi, AROUND, endpoint=False)
    circle = np.cos(beta)[:, None] * u + squash * np.sin(beta)[:, None] * w  # [AROUND, 3]
    centres = np.array([a + o * d for o, _ in rings])  # [R, 3]
    ring_v = centres[:, None] + np.array([r for _, r in rings])[:, None, None] * circle  # [R, AROUND, 3]
    v = np.concatenate([[a - r0 * d], ring_v.reshape(-1, 3), [b + r1 * d]])
    R = len(rings)
    index = 1 + np.arange(R * AROUND).reshape(R, AROUND)
    nxt = np.roll(index, -1, 1)
    quads = np.stack([index[:-1], nxt[:-1], nxt[1:], index[1:]], -1).reshape(-1, 4)
    f = np.concatenate([
        np.stack([np.zeros(AROUND, int), nxt[0], index[0]], -1),
        quads[:, [0, 1, 2]], quads[:, [0, 2, 3]],
        np.stack([np.full(AROUND, len(v) - 1), index[-1], nxt[-1]], -1),
    ])  # fmt: skip
    # A sphere (zero length) counts as the middle of its bone: no blending with neighbours.
    t = np.clip(((v - a) @ d) / length, 0, 1) if length > 0 else np.full(len(v), 0.5)
    return v, f, t, a + np.outer(t * length, d)


def _trunk_weights(v: np.ndarray) -> np.ndarray:
    """Trunk skinning over pelvis, spine1-3 by height (hat functions). [V, 24]"""
    knots = [0, 3, 6, 9]
    heights = JOINTS[knots, 1]
    W = np.zeros((len(v), 24))
    y = np.clip(v[:, 1], heights[0], heights[-1])
    for i, j in enumerate(knots):
        lo = heights[i - 1] if i else heights[0] - 1
        hi = heights[i + 1] if i + 1 < len(knots) else heights[-1] + 1
        W[:, j] = np.minimum(np.clip((y - lo) / (heights[i] - lo), 0, 1), np.clip((hi - y) / (hi - heights[i]), 0, 1))
    return W / W.sum(1, keepdims=True)


def body_mesh():
    """Vertices, faces, weights [V,24], axis points [V,3] and owner joint [V] of the body."""
    parts = [capsule(np.array([0.0, -0.12, 0.0]), np.array([0.0, 0.46, 0.0]), 0.15, 0.15, squash=0.6)]
    weights = [_trunk_weights(parts[0][0])]
    owners = [np.zeros(len(parts[0][0]), int)]
    for owner, a, b, r0, r1, child in _limbs():
        v, f, t, axis = capsule(a, b, r0, r1)
        W = np.zeros((len(v), 24))
        start = 0.5 * (1 - smoothstep(0.0, 0.25, t)) if PARENTS[owner] >= 0 else 0 * t
        end = 0.5 * smoothstep(0.75, 1.0, t) if child >= 0 else 0 * t
        W[:, owner] = 1 - start - end
        W[:, max(PARENTS[owner], 0)] += start
        if child >= 0:
            W[:, child] += end
        parts.append((v, f, t, axis))
        weights.append(W)
        owners.append(np.full(len(v), owner))
    offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
    v = np.concatenate([p[0] for p in parts])
    f = np.concatenate([p[1] + o for p, o in zip(parts, offsets)])
    return v, f, np.concatenate(weights), np.concatenate([p[3] for p in parts]), np.concatenate(owners)


def body_regions(v: np.ndarray, owner: np.ndarray) -> np.ndarray:
    """Hair on the back and top of the head, eyes and lips on its front, clothing on the trunk and thighs."""
    d = v - (JOINTS[15] + [0, 0.08, -0.01])
    labels = np.where(np.isin(owner, [0, 1, 2]), REGIONS["clothing"], REGIONS["skin"])
    head = owner == 15
    labels[head & ((d[:, 1] > 0.04) | (d[:, 2] < -0.03))] = REGIONS["hair"]
    for x in (0.035, -0.035):
        labels[head & (np.linalg.norm(d - [x, 0.01, 0.1], axis=1) < 0.025)] = REGIONS["eyes"]
    labels[head & (np.linalg.norm(d - [0, -0.05, 0.09], axis=1) < 0.025)] = REGIONS["lips"]
    return labels


def smpl_arrays(num_betas: int, seed: int) -> dict[str, np.ndarray]:
    """All arrays of a procedural SMPL file, in SMPL's layout (before packing)."""
    rng = np.random.default_rng(seed)
    v, f, W, axis, owner = body_mesh()
    named = np.stack([0.08 * v * [0, 1, 0], 0.15 * (v - axis) * [1, 0, 1], 0.1 * (v - axis)], -1)[..., :num_betas]
    rest = smooth_fields(v, max(num_betas - named.shape[-1], 0), rng, 0.01, length=0.3)
    posedirs = smooth_fields(v, 207, rng, 0.003, length=0.3)
    posedirs *= np.repeat(4 * W[:, 1:] * (1 - W[:, 1:]), 9, axis=1)[:, None, :]  # only where joints bend
    return {
        "v_template": v,
        "f": f,
        "shapedirs": np.concatenate([named, rest], -1),
        "posedirs": posedirs,
        "J_regressor": fit_regressor(v[None], JOINTS[None], k=24),
        "weights": W,
        "avatarkit_regions": body_regions(v, owner),
    }
