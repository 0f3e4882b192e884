"""Solid procedural textures of synthetic subjects, fixed to the canonical body.

Colour is a function of the canonical (rest-pose) surface point, its canonical
normal and its semantic region only, so it moves with the body and does not change
with pose or view: what a mesh-bound Gaussian avatar can learn exactly. Feature
sizes are given in "texels", the width of one pixel at the default resolution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

# Appearance regions (internal codes; body-model labels are mapped onto them).
SKIN, HAIR, EYE, LIPS, CLOTHING, TEETH, EYEBROWS = 0, 1, 2, 3, 4, 5, 6
REGION_NAMES = {"skin": SKIN, "hair": HAIR, "eyes": EYE, "lips": LIPS, "clothing": CLOTHING, "teeth": TEETH,
                "eyebrows": EYEBROWS}  # fmt: skip

# Palette rows.
_P_SKIN, _P_FRECKLE, _P_HAIR, _P_HAIR_LIGHT, _P_IRIS, _P_LIPS, _P_CLOTH_A, _P_CLOTH_B, _P_CLOTH_LINE = range(9)

_SKIN_TONES = np.array([[0.93, 0.76, 0.64], [0.84, 0.63, 0.49], [0.66, 0.46, 0.34], [0.46, 0.31, 0.23]])
_HAIR_TONES = np.array([[0.16, 0.10, 0.06], [0.35, 0.22, 0.12], [0.62, 0.45, 0.25], [0.08, 0.07, 0.07]])
_IRIS_TONES = np.array([[0.25, 0.45, 0.70], [0.38, 0.24, 0.12], [0.30, 0.50, 0.30]])
_CLOTH_TONES = np.array([[0.62, 0.12, 0.14], [0.12, 0.22, 0.50], [0.15, 0.40, 0.25], [0.85, 0.75, 0.35]])


@dataclass
class Appearance:
    """Everything the texture needs besides the surface point.

    Attributes:
        palette: base colours, rows as the ``_P_*`` constants. [9, 3]
        texel: metres per texel (one default-resolution pixel at the subject).
        eye_centres: eyeball centres in the canonical frame (zeros without eyes). [2, 3]
        eye_radius: eyeball radius in metres (0 without eyes).
        light: unit direction towards the light, in the canonical frame. [3]
        seed: noise seed.
    """

    palette: np.ndarray
    texel: float
    eye_centres: np.ndarray
    eye_radius: float
    light: np.ndarray
    seed: int


def make_appearance(seed: int, texel: float, eye_centres: np.ndarray | None, eye_radius: float) -> Appearance:
    """A subject's palette and constants, deterministic from ``seed``."""
    rng = np.random.default_rng(seed + 7919)
    skin = _SKIN_TONES[rng.integers(len(_SKIN_TONES))] * rng.uniform(0.96, 1.04, 3)
    hair = _HAIR_TONES[rng.integers(len(_HAIR_TONES))]
    cloth = _CLOTH_TONES[rng.permutation(len(_CLOTH_TONES))[:2]]
    palette = np.stack(
        [
            skin,
            skin * np.array([0.72, 0.58, 0.50]),  # freckles: darker, warmer
            hair,
            np.minimum(hair * 1.8 + 0.06, 1.0),
            _IRIS_TONES[rng.integers(len(_IRIS_TONES))],
            skin * np.array([0.86, 0.58, 0.58]),
            cloth[0],
            cloth[1],
            np.array([0.92, 0.90, 0.84]),
        ]
    )
    light = np.array([0.35, 0.55, 0.75])
    centres = np.zeros((2, 3)) if eye_centres is None else np.asarray(eye_centres, np.float64)
    return Appearance(np.clip(palette, 0, 1), float(texel), centres, float(eye_radius), light / np.linalg.norm(light), seed)


@numba.njit(cache=True, inline="always")
def _hash(ix, iy, iz, seed):
    """A lattice point's pseudo-random value in [0, 1); 31-bit arithmetic avoids overflow."""
    h = (ix * 73856093 + iy * 19349663 + iz * 83492791 + seed * 2654435761) & 0x7FFFFFFF
    h = ((h >> 13) ^ h) * 1274126177 & 0x7FFFFFFF
    h = ((h >> 16) ^ h) * 668265263 & 0x7FFFFFFF
    return ((h >> 7) & 0xFFFFF) / 1048576.0


@numba.njit(cache=True)
def _value_noise(x, y, z, seed):
    """Smooth 3D value noise in [0, 1] with unit lattice spacing."""
    fx, fy, fz = math.floor(x), math.floor(y), math.floor(z)
    ix, iy, iz = int(fx), int(fy), int(fz)
    tx, ty, tz = x - fx, y - fy, z - fz
    tx, ty, tz = tx * tx * (3 - 2 * tx), ty * ty * (3 - 2 * ty), tz * tz * (3 - 2 * tz)
    acc = 0.0
    for dz in range(2):
        wz = tz if dz else 1 - tz
        for dy in range(2):
            wy = ty if dy else 1 - ty
            for dx in range(2):
                wx = tx if dx else 1 - tx
                acc += wx * wy * wz * _hash(ix + dx, iy + dy, iz + dz, seed)
    return acc


@numba.njit(cache=True)
def _fbm(x, y, z, seed):
    """Three octaves of value noise, in [0, 1]."""
    return 0.57 * _value_noise(x, y, z, seed) + 0.29 * _value_noise(2 * x, 2 * y, 2 * z, seed + 1) + 0.14 * _value_noise(4 * x, 4 * y, 4 * z, seed + 2)


@numba.njit(cache=True)
def _spots(x, y, z, seed, density, radius):
    """Soft round spots on a unit cell grid: 1 at a spot's centre, 0 away from spots.

    A spot (in a ``density`` share of cells) is centred at least ``radius`` from its
    cell's faces, so only the point's own cell needs checking.
    """
    ix, iy, iz = int(math.floor(x)), int(math.floor(y)), int(math.floor(z))
    if _hash(ix, iy, iz, seed) > density:
        return 0.0
    span = 1.0 - 2.0 * radius
    px = ix + radius + span * _hash(ix, iy, iz, seed + 11)
    py = iy + radius + span * _hash(ix, iy, iz, seed + 12)
    pz = iz + radius + span * _hash(ix, iy, iz, seed + 13)
    d = math.sqrt((x - px) ** 2 + (y - py) ** 2 + (z - pz) ** 2) / radius
    return 1.0 - d * d * (3 - 2 * d) if d < 1.0 else 0.0


@numba.njit(cache=True)
def _smoothstep(e0, e1, x):
    t = min(max((x - e0) / (e1 - e0), 0.0), 1.0)
    return t * t * (3 - 2 * t)


@numba.njit(cache=True)
def _skin(x, y, z, pal, seed, out):
    blotch = _fbm(x / 14.0, y / 14.0, z / 14.0, seed)
    pores = _value_noise(x / 2.5, y / 2.5, z / 2.5, seed + 5)
    freckle = 0.85 * _spots(x / 7.0, y / 7.0, z / 7.0, seed + 20, 0.35, 0.3)  # ~2 texels wide
    tone = (0.90 + 0.18 * blotch) * (0.96 + 0.08 * pores)
    for k in range(3):
        out[k] = pal[_P_SKIN, k] * tone * (1 - freckle) + pal[_P_FRECKLE, k] * freckle


@numba.njit(cache=True)
def _hair(x, y, z, pal, seed, out):
    # Strands run down the head: stripes across the arc length around the vertical axis,
    # wavy where low-frequency noise bends them.
    arc = math.atan2(x, z) * math.sqrt(x * x + z * z)
    bend = 2.5 * _fbm(x / 12.0, y / 12.0, z / 12.0, seed + 30)
    strand = 0.5 + 0.5 * math.sin(2 * math.pi * (arc / 4.0 + bend))
    clump = _fbm(arc / 9.0, y / 24.0, 0.0, seed + 31)
    mix = 0.65 * strand * strand * (0.4 + 0.6 * clump)
    for k in range(3):
        out[k] = pal[_P_HAIR, k] * (1 - mix) + pal[_P_HAIR_LIGHT, k] * mix


@numba.njit(cache=True)
def _eye(dx, dy, dz, pal, seed, out):
    """Sclera, iris and pupil of an eyeball looking along +z; (dx, dy, dz) from its centre."""
    r = math.sqrt(dx * dx + dy * dy + dz * dz) + 1e-12
    angle = math.acos(min(max(dz / r, -1.0), 1.0))
    if angle < 0.20:
        for k in range(3):
            out[k] = 0.03
        return
    if angle < 0.50:
        phi = math.atan2(dy, dx)
        streak = _value_noise(phi * 7.0, angle * 12.0, 0.0, seed + 40)
        limbus = _smoothstep(0.40, 0.50, angle)  # dark ring at the iris edge
        shade = (0.65 + 0.55 * streak) * (1 - 0.6 * limbus)
        for k in range(3):
            out[k] = min(pal[_P_IRIS, k] * shade, 1.0)
        return
    vein = _smoothstep(0.9, 1.4, angle) * 0.12
    out[0], out[1], out[2] = 0.93, 0.90 - vein, 0.88 - vein


@numba.njit(cache=True)
def _lips(x, y, z, pal, seed, out):
    crease = 0.5 + 0.5 * math.sin(2 * math.pi * x / 4.0)  # fine vertical lip lines
    tone = (0.88 + 0.2 * _fbm(x / 6.0, y / 6.0, z / 6.0, seed + 50)) * (0.95 + 0.05 * crease)
    for k in range(3):
        out[k] = pal[_P_LIPS, k] * tone


@numba.njit(cache=True)
def _cloth(u, v, pal, out):
    """Plaid of two colours with a light over-check line and a twill weave, in texels."""
    a = _smoothstep(0.0, 0.1, (u / 16.0) % 1.0) * (1 - _smoothstep(0.38, 0.48, (u / 16.0) % 1.0))
    b = _smoothstep(0.0, 0.1, (v / 16.0) % 1.0) * (1 - _smoothstep(0.38, 0.48, (v / 16.0) % 1.0))
    line = max(1 - abs(((u / 16.0 + 0.25) % 1.0) - 0.5) * 16.0 / 0.9, 1 - abs(((v / 16.0 + 0.25) % 1.0) - 0.5) * 16.0 / 0.9, 0.0)
    weave = 0.93 + 0.07 * math.sin(2 * math.pi * (u + v) / 3.0)
    t = 0.5 * (a + b)
    for k in range(3):
        base = pal[_P_CLOTH_A, k] * (1 - t) + pal[_P_CLOTH_B, k] * t
        out[k] = (base * (1 - 0.8 * line) + pal[_P_CLOTH_LINE, k] * 0.8 * line) * weave


@numba.njit(cache=True)
def _albedo(p, n, region, pal, texel, centre, eye_centres, eye_radius, seed, out):
    x, y, z = (p[0] - centre[0]) / texel, (p[1] - centre[1]) / texel, (p[2] - centre[2]) / texel
    if region == EYE and eye_radius > 0:
        e = 0 if abs(p[0] - eye_centres[0, 0]) < abs(p[0] - eye_centres[1, 0]) else 1
        _eye(p[0] - eye_centres[e, 0], p[1] - eye_centres[e, 1], p[2] - eye_centres[e, 2], pal, seed, out)
    elif region == HAIR:
        _hair(x, y, z, pal, seed, out)
    elif region == EYEBROWS:
        _hair(x, y, z, pal, seed + 60, out)
        for k in range(3):
            out[k] *= 0.7
    elif region == TEETH:
        tone = 0.9 + 0.1 * _value_noise(x / 3.0, y / 3.0, z / 3.0, seed + 70)
        out[0], out[1], out[2] = 0.92 * tone, 0.89 * tone, 0.80 * tone
    elif region == LIPS:
        _lips(x, y, z, pal, seed, out)
    elif region == CLOTHING:
        # Sides of the body carry the check along depth, so it is not smeared there.
        _cloth(z if abs(n[0]) > abs(n[2]) else x, y, pal, out)
    else:
        _skin(x, y, z, pal, seed, out)


@numba.njit(cache=True)
def _shade(p, n, region, pal, texel, centre, eye_centres, eye_radius, light, seed, out):
    _albedo(p, n, region, pal, texel, centre, eye_centres, eye_radius, seed, out)
    norm = math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]) + 1e-12
    lambert = max((n[0] * light[0] + n[1] * light[1] + n[2] * light[2]) / norm, 0.0)
    for k in range(3):
        out[k] = min(out[k] * (0.6 + 0.45 * lambert), 1.0)


@numba.njit(cache=True, parallel=True)
def _fragment_kernel(face, bary, faces, attributes, regions, pal, texel, centre, eye_centres, eye_radius, light, seed, out):
    height, width = face.shape
    for i in numba.prange(height):
        p = np.empty(3)
        n = np.empty(3)
        for j in range(width):
            f = face[i, j]
            if f < 0:
                continue
            nearest, best = 0, -1.0
            for k in range(3):
                if bary[i, j, k] > best:
                    nearest, best = faces[f, k], bary[i, j, k]
            for c in range(3):
                p[c] = 0.0
                n[c] = 0.0
                for k in range(3):
                    p[c] += bary[i, j, k] * attributes[faces[f, k], c]
                    n[c] += bary[i, j, k] * attributes[faces[f, k], 3 + c]
            # A subpixel takes the region of its nearest corner, so regions follow mesh edges.
            _shade(p, n, regions[nearest], pal, texel, centre, eye_centres, eye_radius, light, seed, out[i, j])


def shade_fragments(
    app: Appearance,
    face: np.ndarray,
    bary: np.ndarray,
    faces: np.ndarray,
    attributes: np.ndarray,
    regions: np.ndarray,
    centre: np.ndarray,
) -> np.ndarray:
    """Shaded colour at rasterized fragments, from the canonical surface they hit.

    Args:
        app: the subject's appearance.
        face: triangle per pixel, -1 where empty. [H, W]
        bary: perspective-correct barycentrics. [H, W, 3]
        faces: the triangles. [F, 3]
        attributes: canonical position and normal per vertex. [V, 6]
        regions: region code per vertex (SKIN, HAIR, ...). [V]
        centre: point the solid texture is centred on. [3]

    Returns:
        RGB in 0..1, black where empty. [H, W, 3]
    """
    out = np.zeros((*face.shape, 3), np.float64)  # [H, W, 3]
    _fragment_kernel(
        face, bary, np.ascontiguousarray(faces, np.int64), np.ascontiguousarray(attributes, np.float64),
        np.ascontiguousarray(regions, np.int64), app.palette, app.texel, np.asarray(centre, np.float64),
        app.eye_centres, app.eye_radius, app.light, app.seed, out,
    )  # fmt: skip
    return out.astype(np.float32)
