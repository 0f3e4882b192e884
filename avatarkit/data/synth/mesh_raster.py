"""A z-buffer triangle rasterizer for ground-truth images, independent of the Gaussian one.

Pixel (i, j) spans [j, j+1] x [i, i+1] in the image plane of an OpenCV camera, so
its centre is (j + 0.5, i + 0.5). Barycentrics are perspective-correct; anti-aliasing
is by supersampling and a box filter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import cv2
import numba
import numpy as np

# Triangles with a vertex nearer than this (metres) are dropped rather than clipped:
# synthetic cameras never come that close.
NEAR = 1e-3


@dataclass
class Fragments:
    """The nearest triangle under each pixel centre.

    Attributes:
        face: triangle index, -1 where nothing is drawn. [H, W]
        bary: perspective-correct barycentrics of that triangle. [H, W, 3]
        depth: camera-space z, inf where nothing is drawn. [H, W]
    """

    face: np.ndarray
    bary: np.ndarray
    depth: np.ndarray

    @property
    def coverage(self) -> np.ndarray:
        """1 where a triangle is drawn. [H, W] float32"""
        return (self.face >= 0).astype(np.float32)


@numba.njit(cache=True)
def _raster_kernel(px, inv_z, faces, face_out, bary_out, iz_out):
    height, width = face_out.shape
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        if inv_z[a] <= 0.0 or inv_z[b] <= 0.0 or inv_z[c] <= 0.0:
            continue
        x0, y0, x1, y1, x2, y2 = px[a, 0], px[a, 1], px[b, 0], px[b, 1], px[c, 0], px[c, 1]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if abs(area) < 1e-12:
            continue
        # Pixels whose centre (j + 0.5) lies inside the triangle's bounding box.
        j0 = max(int(math.ceil(min(x0, x1, x2) - 0.5)), 0)
        j1 = min(int(math.floor(max(x0, x1, x2) - 0.5)), width - 1)
        i0 = max(int(math.ceil(min(y0, y1, y2) - 0.5)), 0)
        i1 = min(int(math.floor(max(y0, y1, y2) - 0.5)), height - 1)
        for i in range(i0, i1 + 1):
            y = i + 0.5
            for j in range(j0, j1 + 1):
                x = j + 0.5
                l0 = ((x1 - x) * (y2 - y) - (x2 - x) * (y1 - y)) / area
                l1 = ((x2 - x) * (y0 - y) - (x0 - x) * (y2 - y)) / area
                l2 = 1.0 - l0 - l1
                if l0 < 0.0 or l1 < 0.0 or l2 < 0.0:
                    continue
                # 1/z is affine in screen space, so it is both the depth test and the
                # weight that makes the barycentrics perspective-correct.
                iz = l0 * inv_z[a] + l1 * inv_z[b] + l2 * inv_z[c]
                if iz <= iz_out[i, j]:
                    continue
                iz_out[i, j] = iz
                face_out[i, j] = f
                bary_out[i, j, 0] = l0 * inv_z[a] / iz
                bary_out[i, j, 1] = l1 * inv_z[b] / iz
                bary_out[i, j, 2] = l2 * inv_z[c] / iz


def project(vertices: np.ndarray, K: np.ndarray, w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates and camera depths of world points.

    Args:
        vertices: world points. [V, 3]
        K: OpenCV intrinsics. [3, 3]
        w2c: OpenCV world-to-camera. [4, 4]

    Returns:
        pixel coordinates (x, y) [V, 2] and depths [V], float64.
    """
    w2c = np.asarray(w2c, np.float64)
    cam = np.asarray(vertices, np.float64) @ w2c[:3, :3].T + w2c[:3, 3]  # [V, 3]
    z = cam[:, 2]
    uvw = cam @ np.asarray(K, np.float64).T  # [V, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        px = uvw[:, :2] / z[:, None]  # [V, 2]
    return px, z


def rasterize(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, w2c: np.ndarray, width: int, height: int) -> Fragments:
    """Nearest triangle, barycentrics and depth at every pixel centre.

    Args:
        vertices: world positions. [V, 3]
        faces: vertex indices of triangles, either winding. [F, 3]
        K: OpenCV intrinsics. [3, 3]
        w2c: OpenCV world-to-camera. [4, 4]
        width: image width.
        height: image height.

    Returns:
        Fragments of an image [height, width].
    """
    px, z = project(vertices, K, w2c)
    inv_z = np.where(z > NEAR, 1.0 / np.maximum(z, NEAR), -1.0)  # [V]
    px = np.nan_to_num(px, nan=0.0, posinf=0.0, neginf=0.0)
    face = np.full((height, width), -1, np.int32)
    bary = np.zeros((height, width, 3), np.float32)
    iz = np.zeros((height, width), np.float64)
    _raster_kernel(px, inv_z, np.ascontiguousarray(faces, np.int64), face, bary, iz)
    with np.errstate(divide="ignore"):
        depth = np.where(face >= 0, 1.0 / iz, np.inf).astype(np.float32)
    return Fragments(face=face, bary=bary, depth=depth)


def interpolate(frags: Fragments, faces: np.ndarray, attributes: np.ndarray) -> np.ndarray:
    """Per-vertex attributes blended with the fragments' barycentrics, zero off the mesh.

    Args:
        frags: fragments of an image [H, W].
        faces: the rasterized triangles. [F, 3]
        attributes: per-vertex values. [V, C]

    Returns:
        Interpolated values. [H, W, C]
    """
    out = np.zeros((*frags.face.shape, attributes.shape[-1]), np.float32)  # [H, W, C]
    hit = frags.face >= 0
    corners = attributes[faces[frags.face[hit]]]  # [N, 3, C]
    out[hit] = np.einsum("nk,nkc->nc", frags.bary[hit], corners)
    return out


def box_downsample(image: np.ndarray, factor: int) -> np.ndarray:
    """Averages ``factor`` x ``factor`` blocks: the area integral over each output pixel.

    Args:
        image: values at subpixel centres. [H * factor, W * factor, C]
        factor: supersampling factor.

    Returns:
        Pixel averages. [H, W, C]
    """
    h, w = image.shape[0] // factor, image.shape[1] // factor
    # INTER_AREA at an integer factor is exactly the block mean, and much faster than numpy.
    out = cv2.resize(np.ascontiguousarray(image, np.float32), (w, h), interpolation=cv2.INTER_AREA)
    return out.reshape(h, w, -1)


def scale_intrinsics(K: np.ndarray, factor: float) -> np.ndarray:
    """Intrinsics of the same camera on a grid ``factor`` times finer. [3, 3]"""
    S = np.diag([factor, factor, 1.0])
    return (S @ np.asarray(K, np.float64)).astype(np.float64)


def render_rgba(
    vertices: np.ndarray,
    faces: np.ndarray,
    K: np.ndarray,
    w2c: np.ndarray,
    width: int,
    height: int,
    shade: Callable[[Fragments], np.ndarray],
    supersample: int = 4,
) -> np.ndarray:
    """An anti-aliased RGBA image of a shaded mesh.

    Args:
        vertices: world positions. [V, 3]
        faces: triangles. [F, 3]
        K: OpenCV intrinsics. [3, 3]
        w2c: OpenCV world-to-camera. [4, 4]
        width: output width.
        height: output height.
        shade: colour in 0..1 at each subpixel of the given fragments. -> [sH, sW, 3]
        supersample: subpixels per pixel along each axis.

    Returns:
        Straight (not premultiplied) colour and coverage alpha. [height, width, 4]
    """
    s = supersample
    frags = rasterize(vertices, faces, scale_intrinsics(K, s), w2c, width * s, height * s)
    alpha = frags.coverage[..., None]  # [sH, sW, 1]
    premult = shade(frags) * alpha  # [sH, sW, 3]
    small = box_downsample(np.concatenate([premult, alpha], axis=-1), s)  # [H, W, 4]
    a = small[..., 3:]
    rgb = np.where(a > 0, small[..., :3] / np.maximum(a, 1e-8), 0.0)  # [H, W, 3]
    return np.concatenate([rgb, a], axis=-1).astype(np.float32)
