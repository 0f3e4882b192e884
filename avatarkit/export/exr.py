"""Depth and alpha passes as OpenEXR, with the camera that rendered them in the header."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR

from avatarkit.atomic import replacing

#: What the camera attributes mean, written into every file.
CAMERA_CONVENTION = "OpenCV pinhole: x right, y down, z forward; K maps camera points to pixels, w2c world to camera"


def write_depth_exr(path: Path, depth: np.ndarray, alpha: np.ndarray, K: np.ndarray, w2c: np.ndarray) -> None:
    """Writes float32 channels ``Z`` (expected depth along the camera's z) and ``A`` (alpha).

    Header attributes: ``K`` (3×3, double), ``w2c`` (4×4, double), ``width``, ``height``
    and ``cameraConvention``. Depth is the rasterizer's expected depth (``RGB+ED``):
    blended z over accumulated alpha, 0 where nothing was drawn.

    Args:
        path: target file.
        depth: expected depth. [H, W]
        alpha: accumulated opacity. [H, W]
        K: intrinsics of the rendered image. [3, 3]
        w2c: world-to-camera transform. [4, 4]
    """
    depth = np.ascontiguousarray(depth, np.float32)
    alpha = np.ascontiguousarray(alpha, np.float32)
    H, W = depth.shape
    header = {
        "compression": OpenEXR.ZIP_COMPRESSION,
        "type": OpenEXR.scanlineimage,
        "K": np.asarray(K, np.float64).reshape(3, 3),
        "w2c": np.asarray(w2c, np.float64).reshape(4, 4),
        "width": int(W),
        "height": int(H),
        "cameraConvention": CAMERA_CONVENTION,
    }
    with replacing(Path(path)) as tmp, OpenEXR.File(header, {"Z": depth, "A": alpha}) as f:
        f.write(str(tmp))
