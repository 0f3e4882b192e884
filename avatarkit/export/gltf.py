"""A skinned, animated avatar as one binary glTF (.glb) with ``KHR_gaussian_splatting``.

Layout (glTF 2.0: +Y up, right-handed, metres, quaternions x y z w):

- node 0 ``avatar``: the splat mesh and its skin, at the scene root with no transform (a
  skinned mesh's own transform is ignored by glTF). Its primitive is a ``POINTS``
  primitive with the extension ``{"kernel": "ellipse", "colorSpace": "srgb_rec709_display"}``
  and the attributes ``POSITION`` (canonical centres), ``KHR_gaussian_splatting:ROTATION``
  (unit quaternions, x y z w), ``:SCALE`` (linear standard deviations), ``:OPACITY``
  (after the sigmoid, in [0, 1]), ``:SH_DEGREE_l_COEF_m`` (m = −l … l, RGB each, the 3DGS
  real SH basis), ``JOINTS_0`` / ``WEIGHTS_0`` (four joints a splat, unsigned bytes,
  weights normalised bytes summing to 255) and ``COLOR_0`` (the diffuse colour and
  opacity, for readers that draw the primitive as points).
- node 1 ``world``: a rotation taking the dataset's up direction to +Y; the skeleton hangs
  below it.
- nodes 2… : one per body joint, named as the body model names them, with the canonical
  pose as their rest TRS; the skin's inverse bind matrices are the canonical joint
  transforms' inverses.
- one animation (with a motion): a rotation channel per joint and a translation channel
  for every joint whose offset from its parent changes (the root), one key per frame at
  ``i / fps`` seconds, linear.

Without a skin-aware reader the file opens as the avatar in its canonical pose.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from avatarkit.avatar.source import AvatarSource, Pose
from avatarkit.errors import AvatarkitError
from avatarkit.export.render import world_up
from avatarkit.export.skin import Skin, build_skin, check_rigid
from avatarkit.export.skin import motion as joint_motion
from avatarkit.gaussians import SH_C0

EXTENSION = "KHR_gaussian_splatting"
FLOAT, UNSIGNED_BYTE = 5126, 5121
#: Components of each accessor type.
COMPONENTS = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}
#: Local translations that differ from the rest pose by more than this (metres) are animated.
MOVING = 1e-6


def sh_attribute(degree: int, index: int) -> str:
    """The extension's name of SH coefficient ``index`` (m = index − degree) of band ``degree``."""
    return f"{EXTENSION}:SH_DEGREE_{degree}_COEF_{index}"


def rotmat_to_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions x y z w of rotation matrices (Shepperd: from the largest of w, x, y, z,
    so no component comes from a difference of nearly equal numbers). [..., 3, 3] → [..., 4]"""
    m = np.asarray(R, np.float64).reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    case = np.argmax(np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], -1), -1)
    q = np.empty((len(m), 4))
    for c, (i, j, k) in ((1, (0, 1, 2)), (2, (1, 2, 0)), (3, (2, 0, 1))):
        sel = case == c
        a = m[sel]
        s = 2 * np.sqrt(np.clip(1 + a[:, i, i] - a[:, j, j] - a[:, k, k], 1e-300, None))  # 4·q_i
        q[sel, i] = s / 4
        q[sel, j] = (a[:, j, i] + a[:, i, j]) / s
        q[sel, k] = (a[:, k, i] + a[:, i, k]) / s
        q[sel, 3] = (a[:, k, j] - a[:, j, k]) / s
    sel = case == 0
    a = m[sel]
    s = 2 * np.sqrt(np.clip(1 + tr[sel], 1e-300, None))  # 4·w
    q[sel] = np.stack([(a[:, 2, 1] - a[:, 1, 2]) / s, (a[:, 0, 2] - a[:, 2, 0]) / s, (a[:, 1, 0] - a[:, 0, 1]) / s, s / 4], -1)
    q *= np.where(q[:, 3:] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q.reshape(*np.shape(R)[:-2], 4)


def local_transforms(globals_: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Each joint's transform relative to its parent (the root's is its global). [..., J, 4, 4]"""
    local = globals_.copy()
    for j, p in enumerate(parents):
        if p >= 0:
            local[..., j, :, :] = np.linalg.inv(globals_[..., p, :, :]) @ globals_[..., j, :, :]
    return local


class _Buffer:
    """The binary chunk: accessors appended one bufferView each, 4-byte aligned."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.views: list[dict[str, Any]] = []
        self.accessors: list[dict[str, Any]] = []

    def add(self, array: np.ndarray, kind: str, *, normalized: bool = False, bounds: bool = False,
            target: int | None = None) -> int:  # fmt: skip
        """Appends ``array`` ([count, components] or [count]) as one accessor; returns its index."""
        array = np.ascontiguousarray(array)
        ctype = FLOAT if array.dtype == np.float32 else UNSIGNED_BYTE
        assert array.dtype in (np.float32, np.uint8), array.dtype
        count = array.shape[0]
        assert array.size == count * COMPONENTS[kind], (array.shape, kind)
        self.data += b"\0" * (-len(self.data) % 4)
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": array.nbytes}
        if target is not None:
            view["target"] = target
        self.data += array.tobytes()
        self.views.append(view)
        acc: dict[str, Any] = {"bufferView": len(self.views) - 1, "componentType": ctype, "count": count, "type": kind}
        if normalized:
            acc["normalized"] = True
        if bounds:
            flat = array.reshape(count, -1)
            cast = float if ctype == FLOAT else int
            acc["min"] = [cast(v) for v in flat.min(0)]
            acc["max"] = [cast(v) for v in flat.max(0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def splat_attributes(buf: _Buffer, skin: Skin) -> dict[str, int]:
    """The splat primitive's attributes, appended to ``buf``."""
    g = skin.gaussians
    n = g.means.shape[0]
    vertex = 34962  # ARRAY_BUFFER
    wxyz = g.quats.double().numpy()
    xyzw = wxyz[:, [1, 2, 3, 0]]
    xyzw /= np.linalg.norm(xyzw, axis=1, keepdims=True)
    opacity = g.opacities.double().numpy().clip(0, 1)
    sh = g.sh.double().numpy()  # [N, K, 3]
    values = [g.means.numpy(), xyzw, g.scales.numpy(), opacity, sh]
    if not all(np.isfinite(v).all() for v in values):
        raise AvatarkitError(f"{n} Gaussians with NaN/Inf attributes; nothing written")
    colour = np.clip(0.5 + SH_C0 * sh[:, 0], 0, 1)  # [N, 3]
    rgba = np.rint(np.concatenate([colour, opacity[:, None]], 1) * 255).astype(np.uint8)
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    attrs = {
        "POSITION": buf.add(f32(g.means.numpy()), "VEC3", bounds=True, target=vertex),
        f"{EXTENSION}:ROTATION": buf.add(f32(xyzw), "VEC4", target=vertex),
        f"{EXTENSION}:SCALE": buf.add(f32(g.scales.numpy().clip(0, None)), "VEC3", target=vertex),
        f"{EXTENSION}:OPACITY": buf.add(f32(opacity), "SCALAR", target=vertex),
    }
    k = 0
    for degree in range(skin.sh_degree + 1):
        for index in range(2 * degree + 1):
            attrs[sh_attribute(degree, index)] = buf.add(f32(sh[:, k]), "VEC3", target=vertex)
            k += 1
    attrs["COLOR_0"] = buf.add(rgba, "VEC4", normalized=True, target=vertex)
    attrs["JOINTS_0"] = buf.add(skin.joints.astype(np.uint8), "VEC4", target=vertex)
    attrs["WEIGHTS_0"] = buf.add(skin.weights.astype(np.uint8), "VEC4", normalized=True, target=vertex)
    return attrs


def trs(local: np.ndarray) -> dict[str, list[float]]:
    """A node's rotation and translation of a rigid 4×4 (glTF omits identity parts)."""
    node: dict[str, list[float]] = {}
    q = rotmat_to_xyzw(local[:3, :3])
    if not np.allclose(q, [0, 0, 0, 1], atol=1e-12):
        node["rotation"] = [float(v) for v in q]
    if np.abs(local[:3, 3]).max() > 0:
        node["translation"] = [float(v) for v in local[:3, 3]]
    return node


def gltf_document(skin: Skin, world: np.ndarray, motion: np.ndarray | None, fps: float,
                  extras: dict[str, Any]) -> tuple[dict[str, Any], bytes]:  # fmt: skip
    """The glTF JSON and binary chunk of a skin, its world rotation and its motion.

    Args:
        skin: canonical splats, joints and weights.
        world: rotation from the dataset's world to glTF's (+Y up). [3, 3]
        motion: each joint's global transform per frame, in the dataset's world, or None. [T, J, 4, 4]
        fps: frames a second of the animation.
        extras: written to ``asset.extras`` (what made the file).
    """
    J = len(skin.joint_names)
    check_rigid(skin.bind, "the canonical pose")
    buf = _Buffer()
    attrs = splat_attributes(buf, skin)
    first_joint = 2
    nodes: list[dict[str, Any]] = [{"name": "avatar", "mesh": 0, "skin": 0}, {"name": "world"}]
    world4 = np.eye(4)
    world4[:3, :3] = world
    nodes[1].update(trs(world4))
    rest = local_transforms(skin.bind, skin.parents)  # [J, 4, 4]
    for j in range(J):
        nodes.append({"name": skin.joint_names[j], **trs(rest[j])})
    for j, p in enumerate(skin.parents):
        parent = nodes[first_joint + p] if p >= 0 else nodes[1]
        parent.setdefault("children", []).append(first_joint + j)
    ibm = np.linalg.inv(skin.bind).transpose(0, 2, 1).reshape(J, 16)  # column-major
    skins = [{"name": "body", "inverseBindMatrices": buf.add(ibm.astype(np.float32), "MAT4"),
              "joints": list(range(first_joint, first_joint + J)),
              "skeleton": first_joint + int(np.flatnonzero(skin.parents < 0)[0])}]  # fmt: skip
    doc: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": "avatarkit", "extras": extras},
        "extensionsUsed": [EXTENSION],
        "scene": 0,
        "scenes": [{"name": "avatar", "nodes": [0, 1]}],
        "nodes": nodes,
        "meshes": [{"name": "splats", "primitives": [
            {"mode": 0, "attributes": attrs, "extensions": {EXTENSION: {"kernel": "ellipse",
                                                                         "colorSpace": "srgb_rec709_display"}}}]}],
        "skins": skins,
    }  # fmt: skip
    if motion is not None and len(motion):
        check_rigid(motion, "the motion")
        doc["animations"] = [animation(buf, motion, skin.parents, rest, first_joint, fps)]
    doc["accessors"], doc["bufferViews"] = buf.accessors, buf.views
    doc["buffers"] = [{"byteLength": len(buf.data)}]
    return doc, bytes(buf.data)


def animation(buf: _Buffer, motion: np.ndarray, parents: np.ndarray, rest: np.ndarray, first_joint: int,
              fps: float) -> dict[str, Any]:  # fmt: skip
    """One key per frame: every joint's rotation, and the translation of joints that move."""
    T, J = motion.shape[:2]
    local = local_transforms(motion, parents)  # [T, J, 4, 4]
    times = buf.add((np.arange(T) / fps).astype(np.float32), "SCALAR", bounds=True)
    samplers: list[dict[str, Any]] = []
    channels: list[dict[str, Any]] = []
    quats = rotmat_to_xyzw(local[..., :3, :3])  # [T, J, 4]
    for j in range(J):
        q = quats[:, j].copy()
        for t in range(1, T):  # the shorter way between keys, so linear interpolation does not spin
            if np.dot(q[t], q[t - 1]) < 0:
                q[t] = -q[t]
        tracks = [("rotation", q.astype(np.float32), "VEC4")]
        if np.abs(local[:, j, :3, 3] - rest[j, :3, 3]).max() > MOVING:
            tracks.append(("translation", local[:, j, :3, 3].astype(np.float32), "VEC3"))
        for path, values, kind in tracks:
            samplers.append({"input": times, "output": buf.add(values, kind), "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": first_joint + j, "path": path}})
    return {"name": "motion", "samplers": samplers, "channels": channels}


def glb_bytes(doc: dict[str, Any], binary: bytes) -> bytes:
    """A GLB container: header, JSON chunk (space-padded), BIN chunk (zero-padded)."""
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(text), b"JSON") + text
            + struct.pack("<I4s", len(binary), b"BIN\0") + binary)  # fmt: skip


def world_rotation(up: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the unit vector ``up`` to +Y. [3, 3]"""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    y = np.array([0.0, 1.0, 0.0])
    axis, c = np.cross(up, y), float(up @ y)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]]) / s
    return np.eye(3) + s * K + (1 - c) * K @ K


@dataclass
class AvatarGlb:
    """A trained avatar as a GLB, with what went into it.

    Attributes:
        data: the file's bytes.
        skin: the canonical splats, joints and weights.
        world: rotation from the dataset's world to glTF's (the ``world`` node). [3, 3]
        motion: each joint's global transform per frame, dataset world. [T, J, 4, 4]
        labels: the frames' names.
    """

    data: bytes
    skin: Skin
    world: np.ndarray
    motion: np.ndarray
    labels: list[str]


def avatar_glb(source: AvatarSource, poses: list[Pose], fps: float) -> AvatarGlb:
    """The GLB of a trained avatar animated by ``poses`` (none: canonical and static)."""
    if fps <= 0:
        raise AvatarkitError(f"fps must be > 0, got {fps}")
    skin = build_skin(source)
    frames = source.frames("all")
    world = world_rotation(world_up(frames)) if frames else np.eye(3)
    moves = joint_motion(source, skin, poses)
    extras = {"method": str(source.cfg.get("method_name", "")), "deformer": skin.deformer,
              "body_model": str(source.cfg["body_model"]["name"]), "fps": fps,
              "frames": [p.label for p in poses]}  # fmt: skip
    doc, binary = gltf_document(skin, world, moves if poses else None, fps, extras)
    return AvatarGlb(glb_bytes(doc, binary), skin, world, moves, [p.label for p in poses])
