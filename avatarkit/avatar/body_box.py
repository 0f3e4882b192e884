"""The projection of a posed body's bounding box: where GauHuman's losses and metrics look."""

from __future__ import annotations

import cv2
import numpy as np


def box_mask(vertices: np.ndarray, K: np.ndarray, w2c: np.ndarray, width: int, height: int,
             margin: float) -> np.ndarray:  # fmt: skip
    """Pixels inside the projection of the vertices' axis-aligned box grown by ``margin``.

    The projection of a box is the convex hull of its eight projected corners; GauHuman
    fills the box's projected faces, which covers the same pixels.

    Args:
        vertices: posed body vertices in world space. [V, 3]
        K: intrinsics, pixel (i, j) spanning [j, j+1] x [i, i+1]. [3, 3]
        w2c: world-to-camera transform. [4, 4]
        width, height: image size.
        margin: metres added on every side of the box.

    Returns:
        Boolean mask. [H, W]
    """
    lo, hi = vertices.min(0) - margin, vertices.max(0) + margin  # [3]
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])  # [8, 3]
    cam = corners @ w2c[:3, :3].T + w2c[:3, 3]  # [8, 3]
    uv = cam @ K.T  # [8, 3]
    uv = uv[:, :2] / np.maximum(uv[:, 2:], 1e-9) - 0.5  # pixel centres at integers
    hull = cv2.convexHull(np.round(uv).astype(np.int32))
    out = np.zeros((height, width), np.uint8)
    cv2.fillConvexPoly(out, hull, 1)
    return out.astype(bool)
