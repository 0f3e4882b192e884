"""An independent GLB reader for the tests: the chunks parsed with struct, accessors as numpy,
node transforms composed from their TRS, and the glTF skinning of points, from the file alone."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

DTYPES = {5126: np.float32, 5121: np.uint8, 5123: np.uint16, 5125: np.uint32}
COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


class Glb:
    """A parsed GLB: ``doc`` (the JSON) and ``bin`` (the binary chunk)."""

    def __init__(self, data: bytes):
        magic, version, total = struct.unpack_from("<4sII", data, 0)
        assert magic == b"glTF" and version == 2 and total == len(data), (magic, version, total, len(data))
        offset, chunks = 12, []
        while offset < total:
            length, kind = struct.unpack_from("<I4s", data, offset)
            assert length % 4 == 0, "chunks are 4-byte aligned"
            chunks.append((kind, data[offset + 8 : offset + 8 + length]))
            offset += 8 + length
        assert [k for k, _ in chunks] == [b"JSON", b"BIN\0"], [k for k, _ in chunks]
        self.doc = json.loads(chunks[0][1].decode())
        self.bin = chunks[1][1]

    @classmethod
    def read(cls, path: Path) -> "Glb":
        return cls(Path(path).read_bytes())

    def accessor(self, index: int) -> np.ndarray:
        """An accessor's values, [count, components] (or [count] for scalars); normalised bytes stay bytes."""
        acc = self.doc["accessors"][index]
        view = self.doc["bufferViews"][acc["bufferView"]]
        dtype = np.dtype(DTYPES[acc["componentType"]])
        n = COMPONENTS[acc["type"]]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        assert "byteStride" not in view
        assert start % dtype.itemsize == 0
        assert acc["count"] * n * dtype.itemsize <= view["byteLength"]
        values = np.frombuffer(self.bin, dtype, acc["count"] * n, start)
        return values.reshape(acc["count"], n) if n > 1 else values

    def primitive(self) -> dict:
        return self.doc["meshes"][0]["primitives"][0]

    def attribute(self, name: str) -> np.ndarray:
        return self.accessor(self.primitive()["attributes"][name])


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions x y z w. [..., 4] → [..., 3, 3]"""
    x, y, z, w = np.moveaxis(np.asarray(q, np.float64), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)  # fmt: skip


def node_matrix(node: dict, rotation=None, translation=None) -> np.ndarray:
    """A node's local matrix from its TRS (``rotation``/``translation`` override the node's)."""
    m = np.eye(4)
    r = node.get("rotation", [0, 0, 0, 1]) if rotation is None else rotation
    t = node.get("translation", [0, 0, 0]) if translation is None else translation
    m[:3, :3] = quat_xyzw_to_matrix(np.asarray(r)) * np.asarray(node.get("scale", [1, 1, 1]))
    m[:3, 3] = t
    return m


def global_matrices(glb: Glb, key: int | None = None) -> list[np.ndarray]:
    """Every node's global matrix, at the rest TRS or at animation key ``key``."""
    nodes = glb.doc["nodes"]
    overrides: dict[tuple[int, str], np.ndarray] = {}
    if key is not None:
        anim = glb.doc["animations"][0]
        for ch in anim["channels"]:
            values = glb.accessor(anim["samplers"][ch["sampler"]]["output"])
            overrides[(ch["target"]["node"], ch["target"]["path"])] = values[key]
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    out: dict[int, np.ndarray] = {}

    def get(i: int) -> np.ndarray:
        if i not in out:
            local = node_matrix(nodes[i], overrides.get((i, "rotation")), overrides.get((i, "translation")))
            out[i] = local if i not in parent else get(parent[i]) @ local
        return out[i]

    return [get(i) for i in range(len(nodes))]


def skin_points(glb: Glb, key: int | None = None) -> np.ndarray:
    """POSITION moved by the skin at animation key ``key`` (glTF: Σ w·G_joint·IBM). [N, 3]"""
    skin = glb.doc["skins"][0]
    G = global_matrices(glb, key)
    ibm = glb.accessor(skin["inverseBindMatrices"]).astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
    S = np.stack([G[node] for node in skin["joints"]]) @ ibm  # [J, 4, 4]
    joints = glb.attribute("JOINTS_0").astype(np.int64)
    weights = glb.attribute("WEIGHTS_0").astype(np.float64) / 255.0
    M = np.einsum("nk,nkab->nab", weights, S[joints])  # [N, 4, 4]
    x = glb.attribute("POSITION").astype(np.float64)
    return np.einsum("nab,nb->na", M[:, :3, :3], x) + M[:, :3, 3]
