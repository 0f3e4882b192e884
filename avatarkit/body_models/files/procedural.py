"""Procedural FLAME-layout head: small, seeded, built in well under a second.

FLAME conventions: metres, y up, the face looks along +z, the subject's left is +x.
The head is one welded surface (skull, face, neck) with a lip seam whose two sides are
separate vertices, so the jaw opens a mouth, plus two eyeball spheres. Shape,
expression and pose-corrective blendshapes are smooth synthetic fields, not learned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avatarkit.body_models.regions import REGIONS

CENTER = np.array([0.0, 0.02, 0.0])
AXES = np.array([0.078, 0.108, 0.098])  # skull ellipsoid semi-axes
ROWS, COLS = 46, 64  # latitude rows of the head cap, longitude columns
THETA_MAX = 2.35  # polar angle where the cap meets the neck tube
NECK_ROWS, NECK_BOTTOM = 10, -0.18
MOUTH_ROW, MOUTH_HALF_WIDTH = 36, 0.36  # seam row and its half-width in azimuth (rad)
EYE = (1.38, 0.43, 0.0125)  # polar angle, |azimuth|, eyeball radius


@dataclass
class Mesh:
    """Vertices, faces and per-vertex tags of a mesh under construction."""

    v: np.ndarray  # [V, 3]
    f: np.ndarray  # [F, 3]
    theta: np.ndarray  # polar angle of each head vertex, nan elsewhere [V]
    phi: np.ndarray  # azimuth, 0 at the face [V]
    part: np.ndarray  # 0 head surface, 1 upper lip copy, 2 left eye, 3 right eye [V]


def smoothstep(a: float, b: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _bump(theta, phi, t0, p0, st, sp):
    return np.exp(-(((theta - t0) / st) ** 2) - ((np.angle(np.exp(1j * (phi - p0))) / sp) ** 2))


def _radius(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Distance from the head centre along each direction: skull plus facial relief."""
    d = np.stack([np.sin(theta) * np.sin(phi), np.cos(theta), np.sin(theta) * np.cos(phi)], -1)
    r = 1.0 / np.sqrt(((d / AXES) ** 2).sum(-1))
    front = np.clip(np.cos(phi), 0, 1)
    r = r - 0.012 * front**2 * smoothstep(1.0, 1.5, theta)  # flatter face than skull
    r = r + 0.028 * _bump(theta, phi, 1.64, 0.0, 0.13, 0.13)  # nose
    r = r + 0.010 * _bump(theta, phi, 1.45, 0.0, 0.16, 0.09)  # nose bridge
    r = r + 0.016 * _bump(theta, phi, 2.12, 0.0, 0.12, 0.32)  # chin
    r = r + 0.006 * _bump(theta, phi, MOUTH_ROW * THETA_MAX / (ROWS - 1), 0.0, 0.07, 0.3)  # lips
    for side in (1, -1):
        r = r - 0.011 * _bump(theta, phi, EYE[0], side * EYE[1], 0.09, 0.14)  # eye sockets
        r = r + 0.007 * _bump(theta, phi, 1.22, side * 0.42, 0.05, 0.25)  # brow ridge
        r = r + 0.016 * _bump(theta, phi, 1.58, side * np.pi / 2, 0.14, 0.08)  # ears
    return r


def _direction(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    return np.stack([np.sin(theta) * np.sin(phi), np.cos(theta), np.sin(theta) * np.cos(phi)], -1)


def _grid_faces(index: np.ndarray, wrap: bool = True) -> np.ndarray:
    """Two triangles per grid cell; ``index`` is [rows, cols] of vertex ids."""
    a, b = index[:-1], index[1:]
    a2, b2 = np.roll(a, -1, 1), np.roll(b, -1, 1)
    if not wrap:
        a, b, a2, b2 = a[:, :-1], b[:, :-1], a2[:, :-1], b2[:, :-1]
    quads = np.stack([a, b, b2, a2], -1).reshape(-1, 4)
    return np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


def head_surface() -> Mesh:
    """The welded skull, face and neck, with duplicated upper-lip seam vertices."""
    theta = np.linspace(0, THETA_MAX, ROWS)[1:]  # the pole is added separately
    phi = np.linspace(0, 2 * np.pi, COLS, endpoint=False)
    T, P = np.meshgrid(theta, phi, indexing="ij")  # [ROWS-1, COLS]
    cap = CENTER + _radius(T, P)[..., None] * _direction(T, P)
    rim = cap[-1]  # [COLS, 3]
    s = np.linspace(0, 1, NECK_ROWS + 1)[1:, None, None]
    neck_ring = np.stack([0.052 * np.sin(phi), np.full_like(phi, 0.0), 0.058 * np.cos(phi)], -1)
    tube_xz = (1 - smoothstep(0, 0.5, s)) * rim + smoothstep(0, 0.5, s) * neck_ring
    tube_y = rim[:, 1] * (1 - s[..., 0]) + NECK_BOTTOM * s[..., 0]
    tube = np.concatenate([tube_xz[..., :1], tube_y[..., None], tube_xz[..., 2:]], -1)
    top = CENTER + _radius(np.zeros(1), np.zeros(1))[:, None] * np.array([[0, 1, 0]])
    grid = np.concatenate([cap, tube]).reshape(-1, 3)
    v = np.concatenate([top, grid])
    index = 1 + np.arange(len(grid)).reshape(-1, COLS)
    seam = MOUTH_ROW - 1  # grid row of the lip seam (the pole is row -1)
    in_mouth = np.abs(np.angle(np.exp(1j * phi))) < MOUTH_HALF_WIDTH
    upper_ids = len(v) + np.arange(in_mouth.sum())
    v = np.concatenate([v, v[index[seam, in_mouth]]])
    # Cells above the seam use the upper-lip copies, cells below keep the originals.
    above = index[: seam + 1].copy()
    above[seam, in_mouth] = upper_ids
    pole_fan = np.stack([np.zeros(COLS, int), np.roll(index[0], -1), index[0]], -1)
    f = np.concatenate([pole_fan, _grid_faces(above), _grid_faces(index[seam:])])
    n_tube = NECK_ROWS * COLS
    th = np.concatenate([[0.0], T.ravel(), np.full(n_tube, np.nan), T[seam, in_mouth]])
    ph = np.concatenate([[0.0], P.ravel(), np.tile(phi, NECK_ROWS), P[seam, in_mouth]])
    part = np.zeros(len(v), int)
    part[upper_ids] = 1
    return Mesh(v, f, th, np.angle(np.exp(1j * ph)), part)


def eyeball(center: np.ndarray, radius: float, tag: int) -> Mesh:
    """A UV sphere tagged as one eye."""
    rows, cols = 10, 16
    theta = np.linspace(0, np.pi, rows + 2)[1:-1]
    phi = np.linspace(0, 2 * np.pi, cols, endpoint=False)
    T, P = np.meshgrid(theta, phi, indexing="ij")
    ring = center + radius * _direction(T, P).reshape(-1, 3)
    v = np.concatenate([center + [[0, radius, 0]], ring, center - [[0, radius, 0]]])
    index = 1 + np.arange(rows * cols).reshape(rows, cols)
    top = np.stack([np.zeros(cols, int), np.roll(index[0], -1), index[0]], -1)
    bottom = np.stack([np.full(cols, len(v) - 1), index[-1], np.roll(index[-1], -1)], -1)
    f = np.concatenate([top, _grid_faces(index), bottom])
    nan = np.full(len(v), np.nan)
    return Mesh(v, f, nan, nan, np.full(len(v), tag))


def merge(*meshes: Mesh) -> Mesh:
    offsets = np.cumsum([0] + [len(m.v) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.v for m in meshes]),
        np.concatenate([m.f + o for m, o in zip(meshes, offsets)]),
        np.concatenate([m.theta for m in meshes]),
        np.concatenate([m.phi for m in meshes]),
        np.concatenate([m.part for m in meshes]),
    )


def head_mesh() -> Mesh:
    """Head surface plus both eyeballs, set into the sockets."""
    head = head_surface()
    eyes = []
    for side, tag in ((1, 2), (-1, 3)):
        theta, phi = np.array([EYE[0]]), np.array([side * EYE[1]])
        surface = CENTER + _radius(theta, phi)[:, None] * _direction(theta, phi)
        eyes.append(eyeball(surface[0] - 0.45 * EYE[2] * _direction(theta, phi)[0], EYE[2], tag))
    return merge(head, *eyes)


def regions(mesh: Mesh) -> np.ndarray:
    """Semantic label (``REGIONS``) of every vertex."""
    th, ph, y = mesh.theta, np.abs(mesh.phi), mesh.v[:, 1]
    with np.errstate(invalid="ignore"):
        hair = (th < 1.05) | ((th < 1.75) & (ph > 1.75)) | ((th < 1.3) & (ph > 0.9))
        brows = (np.abs(th - 1.22) < 0.05) & (ph > 0.18) & (ph < 0.7)
        lips = (np.abs(th - MOUTH_ROW * THETA_MAX / (ROWS - 1)) < 0.075) & (ph < MOUTH_HALF_WIDTH + 0.06)
    labels = np.full(len(mesh.v), REGIONS["skin"])
    labels[hair] = REGIONS["hair"]
    labels[brows] = REGIONS["eyebrows"]
    labels[lips] = REGIONS["lips"]
    labels[np.isnan(th) & (y < NECK_BOTTOM + 0.03) & (mesh.part == 0)] = REGIONS["clothing"]
    labels[mesh.part >= 2] = REGIONS["eyes"]
    return labels


def smooth_fields(
    points: np.ndarray, n: int, rng: np.random.Generator, amplitude: float, length: float = 0.1
) -> np.ndarray:
    """Random smooth displacement fields with decaying amplitude and rising frequency.

    Args:
        points: where to evaluate, metres. [V, 3]
        n: number of fields.
        rng: random source.
        amplitude: displacement of the first field, metres.
        length: distance over which the first fields vary by about one cycle, metres.

    Returns:
        Displacements. [V, 3, n]
    """
    k = np.arange(n)
    freq = 1.0 + 2.0 * np.sqrt(k / max(n, 1))  # cycles per ``length``
    omega = rng.normal(size=(n, 3, 3)) * freq[:, None, None]  # [n, waves, 3]
    phase = rng.uniform(0, 2 * np.pi, size=(n, 3))
    direction = rng.normal(size=(n, 3, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    q = points / length  # [V, 3]
    waves = np.sin(np.einsum("vi,nwi->vnw", q, omega) + phase)  # [V, n, waves]
    fields = np.einsum("vnw,nwi->vin", waves, direction) / 3  # [V, 3, n]
    return fields * (amplitude / (1 + k / 8))


def flame_weights(mesh: Mesh) -> np.ndarray:
    """Skinning weights over global, neck, jaw, left eye, right eye. [V, 5]"""
    th, ph, y = np.nan_to_num(mesh.theta, nan=-1.0), np.abs(mesh.phi), mesh.v[:, 1]
    on_cap = ~np.isnan(mesh.theta)
    mouth = MOUTH_ROW * THETA_MAX / (ROWS - 1)
    lateral = 1 - smoothstep(0.55, 1.25, np.nan_to_num(ph, nan=np.pi))
    # Full jaw weight from the seam's lower side down, none one row above it.
    jaw = np.where(on_cap, smoothstep(mouth - 0.03, mouth, th), smoothstep(-0.11, -0.05, y)) * lateral
    jaw[mesh.part == 1] = 0.0  # upper-lip copies stay with the head
    root = smoothstep(-0.11, -0.16, y) * (mesh.part == 0)
    w = np.zeros((len(mesh.v), 5))
    head = mesh.part <= 1
    w[head, 0] = root[head]
    w[head, 1] = ((1 - root) * (1 - jaw))[head]
    w[head, 2] = ((1 - root) * jaw)[head]
    w[mesh.part == 2, 3] = 1.0
    w[mesh.part == 3, 4] = 1.0
    return w


def flame_regressor(mesh: Mesh) -> np.ndarray:
    """Joint regressor: rings of the neck, the jaw hinges, the eyeball centres. [5, V]"""
    V = len(mesh.v)
    tube = np.isnan(mesh.theta) & (mesh.part == 0)
    tube_rows = (np.flatnonzero(tube).reshape(NECK_ROWS, COLS))
    th, ph = mesh.theta, np.abs(mesh.phi)
    with np.errstate(invalid="ignore"):
        hinge = (np.abs(ph - 1.35) < 0.12) & (np.abs(th - 1.8) < 0.12) & (mesh.part == 0)
    members = [tube_rows[7], tube_rows[2], np.flatnonzero(hinge),
               np.flatnonzero(mesh.part == 2), np.flatnonzero(mesh.part == 3)]  # fmt: skip
    J = np.zeros((5, V))
    for j, ids in enumerate(members):
        J[j, ids] = 1.0 / len(ids)
    return J


def rigid_eyes(fields: np.ndarray, mesh: Mesh) -> np.ndarray:
    """Makes blendshapes move each eyeball as a whole (by its mean displacement)."""
    for tag in (2, 3):
        ids = mesh.part == tag
        fields[ids] = fields[ids].mean(0, keepdims=True)
    return fields


def _features(mesh: Mesh):
    th, ph = np.nan_to_num(mesh.theta, nan=9.0), np.nan_to_num(mesh.phi, nan=0.0)
    mouth = MOUTH_ROW * THETA_MAX / (ROWS - 1)
    return th, ph, mouth


def flame_expressions(mesh: Mesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """Expression blendshapes: a few named ones first, then face-local random fields. [V, 3, n]"""
    th, ph, mouth = _features(mesh)
    corners = sum(_bump(th, ph, mouth, s * MOUTH_HALF_WIDTH, 0.1, 0.2)[:, None] * [s * 0.5, 1, -0.4]
                  for s in (1, -1))  # fmt: skip
    lips = _bump(th, ph, mouth, 0.0, 0.09, 0.4)[:, None]
    brows = sum(_bump(th, ph, 1.22, s * 0.42, 0.12, 0.3) for s in (1, -1))[:, None]
    cheeks = sum(_bump(th, ph, 1.75, s * 0.75, 0.15, 0.25)[:, None] * [s, 0, 0.4] for s in (1, -1))
    lower = (lips * (th > mouth)[:, None]) * [0, -1, 0.2]
    named = [0.008 * corners, 0.008 * lips * [0, 0, 1], 0.008 * brows * [0, 1, 0.1],
             0.005 * brows * [0, -1, 0.2], 0.008 * cheeks, 0.006 * lower]  # fmt: skip
    named = np.stack(named, -1)[..., :n]  # [V, 3, <=6]
    face = (np.clip(np.cos(ph), 0, 1) * smoothstep(0.9, 1.2, th) * (1 - smoothstep(2.2, 2.4, th)))
    rest = smooth_fields(mesh.v, max(n - named.shape[-1], 0), rng, 0.003) * face[:, None, None]
    out = np.concatenate([named, rest], -1) * (mesh.part <= 1)[:, None, None]
    return rigid_eyes(out, mesh)


def flame_shapes(mesh: Mesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """Shape blendshapes: scale, width, height, depth, then random smooth fields. [V, 3, n]"""
    p = mesh.v - CENTER
    named = np.stack([0.08 * p, 0.1 * p * [1, 0, 0], 0.08 * p * [0, 1, 0], 0.08 * p * [0, 0, 1]], -1)[..., :n]
    rest = smooth_fields(mesh.v, max(n - named.shape[-1], 0), rng, 0.004)
    return rigid_eyes(np.concatenate([named, rest], -1), mesh)


def flame_posedirs(mesh: Mesh, weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Synthetic pose correctives where neck and jaw bend, none on the eyes. [V, 3, 36]"""
    fields = smooth_fields(mesh.v, 36, rng, 0.003)
    mask = np.zeros((len(mesh.v), 36))
    for joint in (1, 2):  # neck, jaw: features 9·(joint-1) … 9·joint-1
        w = weights[:, joint]
        mask[:, 9 * (joint - 1) : 9 * joint] = (4 * w * (1 - w))[:, None]
    return fields * mask[:, None, :]


def flame_arrays(num_betas: int, num_expression: int, seed: int) -> dict[str, np.ndarray]:
    """All arrays of a procedural FLAME file, in FLAME's layout (before packing).

    Returns:
        ``v_template`` [V,3], ``f`` [F,3], ``shapedirs`` [V,3,S+E], ``posedirs`` [V,3,36],
        ``J_regressor`` [5,V] dense, ``weights`` [V,5], ``avatarkit_regions`` [V].
    """
    rng = np.random.default_rng(seed)
    mesh = head_mesh()
    weights = flame_weights(mesh)
    shapedirs = np.concatenate([flame_shapes(mesh, num_betas, rng), flame_expressions(mesh, num_expression, rng)], -1)
    return {
        "v_template": mesh.v,
        "f": mesh.f,
        "shapedirs": shapedirs,
        "posedirs": flame_posedirs(mesh, weights, rng),
        "J_regressor": flame_regressor(mesh),
        "weights": weights,
        "avatarkit_regions": regions(mesh),
    }
