"""A raw synthetic capture: the body filmed inside a textured room, for ``avatarkit preprocess``.

Real rigs are calibrated on what surrounds the subject, so the synthetic body stands on
a textured floor inside a textured cylindrical wall; both are solid noise textures
evaluated at world positions (features a few centimetres wide), which SIFT matches
across neighbouring cameras. Written per camera: a view of a calibration object (tilted
cubes where the subject will stand, filmed first, as rigs are calibrated)
``calibration/<cam>.png``, frames ``frames/<cam>/<t>.png``, a background plate
``background/<cam>.png`` (the room without the body), and the truth
the preprocessing should recover: ``ground_truth.npz`` (camera names, ``K`` and
``w2c`` in avatarkit conventions, ``alpha`` of frame 0 per camera) and
``smpl_params.npz`` in the same world.
"""

from __future__ import annotations

import math
from pathlib import Path

import numba
import numpy as np

from avatarkit.data.synth.appearance import _fbm, _spots
from avatarkit.data.synth.mesh_raster import Fragments, box_downsample, interpolate, rasterize, scale_intrinsics
from avatarkit.data.synth.scene import Scene, smpl_sequence_arrays, write_rgb

#: Wall radius and height (metres) and floor half-width around the subject.
WALL_RADIUS, WALL_HEIGHT, FLOOR_HALF = 6.0, 5.0, 6.5
#: Noise lattice spacing of the room texture, metres.
ROOM_FEATURE = 0.3
ROOM_SUPERSAMPLE = 2
#: Textured crates around the rig.
N_BOXES = 10
#: The calibration object: cubes around a column (metres).
CALIBRATION_CUBES = 8
COLUMN_RADIUS, COLUMN_HEIGHT = 0.35, 1.9


def room_mesh(floor_y: float, segments: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """A floor square, a cylindrical wall around the vertical axis and crates inside it.

    Returns:
        vertices [V, 3] and triangles [F, 3].
    """
    n = 24
    xs = np.linspace(-FLOOR_HALF, FLOOR_HALF, n + 1)
    gx, gz = np.meshgrid(xs, xs)
    floor = np.stack([gx.ravel(), np.full(gx.size, floor_y), gz.ravel()], -1)  # [(n+1)^2, 3]
    quads = [(i * (n + 1) + j, i * (n + 1) + j + 1, (i + 1) * (n + 1) + j + 1, (i + 1) * (n + 1) + j)
             for i in range(n) for j in range(n)]  # fmt: skip
    faces = [(a, b, c) for a, b, c, d in quads] + [(a, c, d) for a, b, c, d in quads]
    rows = 6
    angles = np.linspace(-math.pi, math.pi, segments + 1)
    heights = floor_y + np.linspace(0.0, WALL_HEIGHT, rows + 1)
    ga, gh = np.meshgrid(angles, heights)
    wall = np.stack([WALL_RADIUS * np.sin(ga.ravel()), gh.ravel(), WALL_RADIUS * np.cos(ga.ravel())], -1)
    base = len(floor)
    for i in range(rows):
        for j in range(segments):
            a, b = base + i * (segments + 1) + j, base + i * (segments + 1) + j + 1
            c, d = base + (i + 1) * (segments + 1) + j + 1, base + (i + 1) * (segments + 1) + j
            faces += [(a, b, c), (a, c, d)]
    vertices = [floor, wall]
    for k in range(N_BOXES):
        # Crates between the camera ring and the wall: depth for SfM, never in front of the subject.
        angle = 2 * math.pi * (k + 0.5) / N_BOXES
        r = 4.3 + 0.9 * ((k * 7) % 5) / 4
        size = 0.7 + 0.5 * ((k * 3) % 4) / 3
        lift = 0.0 if k % 3 else 1.2
        centre = np.array([r * math.sin(angle), floor_y + lift + size / 2, r * math.cos(angle)])
        _add_box(vertices, faces, centre, size, np.eye(3))
    return np.concatenate(vertices), np.array(faces, np.int64)


def _add_box(vertices: list, faces: list, centre: np.ndarray, size: float, R: np.ndarray) -> None:
    """Appends a cube (8 corners, 12 triangles) to growing vertex and face lists."""
    offset = sum(len(v) for v in vertices)
    unit = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)  # [8, 3]
    vertices.append(centre + (size / 2) * unit @ R.T)
    for quad in ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)):
        a, b, c, d = (offset + q for q in quad)
        faces += [(a, b, c), (a, c, d)]


def calibration_object(centre: np.ndarray, floor_y: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A textured column with tilted cubes around it, where the subject will stand.

    Rigs are calibrated on an object in the middle of the capture volume before the
    capture: seen by every camera at close range, it gives the wide triangulation
    angles SfM starts from, and the column faces each camera, so neighbours match.

    Returns:
        vertices [V, 3] and triangles [F, 3].
    """
    from avatarkit.data.smpl_params import rotvec_to_matrix

    segments, rows = 48, 8
    angles = np.linspace(-math.pi, math.pi, segments + 1)
    heights = floor_y + np.linspace(0.0, COLUMN_HEIGHT, rows + 1)
    ga, gh = np.meshgrid(angles, heights)
    column = np.stack([centre[0] + COLUMN_RADIUS * np.sin(ga.ravel()), gh.ravel(),
                       centre[2] + COLUMN_RADIUS * np.cos(ga.ravel())], -1)  # fmt: skip
    faces: list = []
    for i in range(rows):
        for j in range(segments):
            a, b = i * (segments + 1) + j, i * (segments + 1) + j + 1
            c, d = (i + 1) * (segments + 1) + j + 1, (i + 1) * (segments + 1) + j
            faces += [(a, b, c), (a, c, d)]
    vertices: list = [column]
    rng = np.random.default_rng(seed + 101)
    for k in range(CALIBRATION_CUBES):
        angle = 2 * math.pi * k / CALIBRATION_CUBES + rng.uniform(-0.3, 0.3)
        r = COLUMN_RADIUS + rng.uniform(0.15, 0.35)
        height = floor_y + COLUMN_HEIGHT * (k + 0.5) / CALIBRATION_CUBES
        at = np.array([centre[0] + r * math.sin(angle), height, centre[2] + r * math.cos(angle)])
        _add_box(vertices, faces, at, rng.uniform(0.15, 0.25), rotvec_to_matrix(rng.normal(0, 0.6, 3)))
    return np.concatenate(vertices), np.array(faces, np.int64)


@numba.njit(cache=True, parallel=True)
def _room_kernel(points, hit, scale, seed, out):
    height, width = hit.shape
    s = scale
    for i in numba.prange(height):
        for j in range(width):
            if not hit[i, j]:
                continue
            x, y, z = points[i, j, 0] * s, points[i, j, 1] * s, points[i, j, 2] * s
            spot = _spots(x * 0.35, y * 0.35, z * 0.35, seed + 7, 0.5, 0.3)
            for c in range(3):
                coarse = _fbm(x + 17.0 * c, y - 5.0 * c, z + 3.0 * c, seed + 31 * c)
                fine = _fbm(5.0 * x + 3.0 * c, 5.0 * y + 11.0 * c, 5.0 * z - 7.0 * c, seed + 57 * c)
                v = 0.5 + 2.4 * (0.5 * coarse + 0.5 * fine - 0.5)
                v = v * (1.0 - spot) + (0.95 if c == (seed % 3) else 0.1) * spot
                out[i, j, c] = min(max(v, 0.0), 1.0)


def shade_room(frags: Fragments, faces: np.ndarray, vertices: np.ndarray, first_face: int, seed: int) -> np.ndarray:
    """Room colour at fragments whose triangle index is ``first_face`` or more. [H, W, 3]"""
    hit = frags.face >= first_face
    points = interpolate(frags, faces, vertices)  # [H, W, 3]
    out = np.zeros((*hit.shape, 3), np.float64)
    _room_kernel(points.astype(np.float64), hit, 1.0 / ROOM_FEATURE, seed, out)
    return out.astype(np.float32)


def render_capture(scene: Scene, c: int, room: tuple[np.ndarray, np.ndarray], seed: int,
                   body_v: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """One camera's view of ``room`` with (or, ``body_v`` None, without) the body.

    Returns:
        RGB [H, W, 3] and the body's coverage [H, W].
    """
    room_v, room_f = room
    body_f = scene.posed.faces
    if body_v is None:
        vertices, faces, first = room_v, room_f, 0
    else:
        vertices = np.concatenate([body_v, room_v])
        faces = np.concatenate([body_f, room_f + len(body_v)])
        first = len(body_f)
    s, res = ROOM_SUPERSAMPLE, scene.resolution
    frags = rasterize(vertices, faces, scale_intrinsics(scene.rig.K[c], s), scene.rig.w2c[c], res * s, res * s)
    rgb = shade_room(frags, faces, vertices, first, seed)
    body = (frags.face >= 0) & (frags.face < first)
    if body.any():
        body_frags = Fragments(np.where(body, frags.face, -1).astype(np.int32), frags.bary, frags.depth)
        rgb = np.where(body[..., None], scene.texture(body_frags), rgb)
    out = box_downsample(np.concatenate([rgb, body[..., None].astype(np.float32)], -1), s)
    return out[..., :3], out[..., 3]


def write_capture(out: Path, scene: Scene, seed: int) -> Path:
    """Writes calibration views, frames, background plates and the ground truth of ``scene``."""
    floor_y = float(scene.posed.vertices[..., 1].min()) - 0.005
    room = room_mesh(floor_y)
    centre = 0.5 * (scene.posed.vertices.reshape(-1, 3).min(0) + scene.posed.vertices.reshape(-1, 3).max(0))
    obj_v, obj_f = calibration_object(centre, floor_y, seed)
    calib_room = (np.concatenate([room[0], obj_v]), np.concatenate([room[1], obj_f + len(room[0])]))
    names = [f"cam{c:02d}" for c in range(scene.n_cameras)]
    alphas = []
    for c, name in enumerate(names):
        write_rgb(out / "calibration" / f"{name}.png", render_capture(scene, c, calib_room, seed)[0])
        write_rgb(out / "background" / f"{name}.png", render_capture(scene, c, room, seed)[0])
        for t in range(scene.n_frames):
            rgb, alpha = render_capture(scene, c, room, seed, scene.posed.vertices[t])
            write_rgb(out / "frames" / name / f"{t:06d}.png", rgb)
            if t == 0:
                alphas.append(alpha)
    np.savez(out / "ground_truth.npz", names=np.array(names), K=scene.rig.K, w2c=scene.rig.w2c, alpha=np.stack(alphas))
    np.savez(out / "smpl_params.npz", **smpl_sequence_arrays(scene))
    return out
