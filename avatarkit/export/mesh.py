"""The posed body mesh as OBJ, PLY or GLB (written by trimesh)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from avatarkit.atomic import replacing
from avatarkit.errors import AvatarkitError

MESH_FORMATS = ("obj", "ply", "glb")


def write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Writes a triangle mesh; the format follows the suffix (.obj, .ply or .glb).

    Args:
        path: target file.
        vertices: posed vertices in world space. [V, 3]
        faces: vertex indices. [F, 3]
    """
    kind = path.suffix.lower().lstrip(".")
    if kind not in MESH_FORMATS:
        raise AvatarkitError(f"{path}: mesh format '{kind}' is not one of {list(MESH_FORMATS)}")
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False)
    with replacing(path) as tmp:
        mesh.export(str(tmp), file_type=kind)
