"""The differentiable projection every backend shares: 3D Gaussians to screen-space ellipses.

Conventions follow gsplat so that its checkpoints and trainers carry over: OpenCV
cameras (+z forward, y down), pixel centres at integer + 0.5, conics stored as
(a, b, c) with Mahalanobis half-distance ``σ = ½(a·dx² + c·dy²) + b·dx·dy``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

#: Contributions below this alpha are skipped (8-bit invisible), as in 3DGS.
ALPHA_MIN = 1.0 / 255.0
#: Largest screen-space extent considered, in standard deviations (gsplat's value).
MAX_EXTENT = 3.33
#: How far outside the image, as a fraction of the half field of view, the EWA Jacobian
#: is still evaluated at the true position; beyond it the Jacobian is frozen so that
#: Gaussians far off-axis do not blow up into huge ellipses.
FOV_MARGIN = 0.3


@dataclass
class Projection:
    """Per-camera screen-space Gaussians. Culled ones have ``radii == 0``.

    Attributes:
        means2d: pixel-space centres. [C, N, 2]
        conics: inverse 2D covariances as (a, b, c). [C, N, 3]
        depths: camera-space z. [C, N]
        radii: half extents in pixels of the screen box, 0 where culled. [C, N, 2]
        opacities: opacities, times the antialiasing compensation when on. [C, N]
        compensations: Mip-Splatting opacity factors, None in classic mode. [C, N]
    """

    means2d: Tensor
    conics: Tensor
    depths: Tensor
    radii: Tensor
    opacities: Tensor
    compensations: Optional[Tensor]


# The projection is written on per-component tensors ([N] or [C, N]) rather than on
# [..., 3, 3] matrices: on CPU, batched 3×3 matmuls and reductions over tiny trailing
# dimensions cost far more than the arithmetic, while contiguous elementwise ops do not.
Vec3 = tuple[Tensor, Tensor, Tensor]


def dot3(a: Vec3, b: Vec3) -> Tensor:
    """Componentwise dot product of two 3-vectors of tensors (fused multiply-adds: fewer passes)."""
    return torch.addcmul(torch.addcmul(a[0] * b[0], a[1], b[1]), a[2], b[2])


def rotation_rows(quats: Tensor) -> tuple[Vec3, Vec3, Vec3]:
    """Rows of the rotation matrices of (not necessarily unit) wxyz quaternions.

    Args:
        quats: rotations, wxyz. [N, 4]

    Returns:
        Three rows, each three [N] tensors.
    """
    w, x, y, z = (c.contiguous() for c in quats.unbind(-1))
    # R = I + (2 / |q|²)·(...) normalises without a square root.
    r = 2.0 / (w * w + x * x + y * y + z * z).clamp_min(1e-24)
    xx, yy, zz = r * x * x, r * y * y, r * z * z
    xy, xz, yz = r * x * y, r * x * z, r * y * z
    wx, wy, wz = r * w * x, r * w * y, r * w * z
    return (
        (1 - yy - zz, xy - wz, xz + wy),
        (xy + wz, 1 - xx - zz, yz - wx),
        (xz - wy, yz + wx, 1 - xx - yy),
    )


def covariance_from_quat_scale(quats: Tensor, scales: Tensor) -> Tensor:
    """3D covariances Σ = R S Sᵀ Rᵀ.

    Args:
        quats: rotations, wxyz, not necessarily unit. [N, 4]
        scales: standard deviations along the rotated axes (linear). [N, 3]

    Returns:
        Covariances. [N, 3, 3]
    """
    rows = rotation_rows(quats)
    s = tuple(c.contiguous() for c in scales.unbind(-1))
    m = [tuple(row[k] * s[k] for k in range(3)) for row in rows]  # rows of M = R S
    return torch.stack([torch.stack([dot3(m[i], m[j]) for j in range(3)], -1) for i in range(3)], -2)


def camera_frame(means: Tensor, viewmats: Tensor) -> tuple[Vec3, tuple[Vec3, Vec3, Vec3]]:
    """Centres in every camera's frame, and the camera rotations as broadcastable rows.

    Args:
        means: world-space centres. [N, 3]
        viewmats: world-to-camera transforms. [C, 4, 4]

    Returns:
        Camera-space x, y, z, each [C, N], and the rows of each camera's rotation, each
        component [C, 1].
    """
    p = tuple(c.contiguous()[None, :] for c in means.unbind(-1))  # [1, N] each
    rot = tuple(tuple(viewmats[:, i, k, None] for k in range(3)) for i in range(3))  # [C, 1] each
    xyz = tuple(dot3(rot[i], p) + viewmats[:, i, 3, None] for i in range(3))  # [C, N] each
    return xyz, rot


def ewa_covariance(
    t0: Vec3, t1: Vec3, quats: Optional[Tensor], scales: Optional[Tensor], covars: Optional[Tensor]
) -> tuple[Tensor, Tensor, Tensor]:
    """The 2D covariance T Σ Tᵀ for T with rows ``t0``, ``t1``.

    With quats and scales, T Σ Tᵀ = A Aᵀ for A = T R S, which never forms Σ.

    Args:
        t0: first row of T, components [C, N].
        t1: second row of T, components [C, N].
        quats: rotations, or None when ``covars`` is given. [N, 4]
        scales: scales, or None when ``covars`` is given. [N, 3]
        covars: precomputed world covariances (assumed symmetric). [N, 3, 3]

    Returns:
        The xx, xy and yy entries, each [C, N].
    """
    if covars is None:
        rows = rotation_rows(quats)
        s = tuple(c.contiguous() for c in scales.unbind(-1))
        cols = [tuple(rows[j][k] for j in range(3)) for k in range(3)]  # columns of R
        a0 = tuple(dot3(t0, cols[k]) * s[k] for k in range(3))  # row 0 of A = T R S
        a1 = tuple(dot3(t1, cols[k]) * s[k] for k in range(3))
        return dot3(a0, a0), dot3(a0, a1), dot3(a1, a1)
    sig = [[covars[:, i, j].contiguous() for j in range(3)] for i in range(3)]
    s0 = tuple(dot3(t0, tuple(sig[j][k] for j in range(3))) for k in range(3))  # row 0 of T Σ
    s1 = tuple(dot3(t1, tuple(sig[j][k] for j in range(3))) for k in range(3))
    return dot3(s0, t0), dot3(s0, t1), dot3(s1, t1)


def pinhole(
    x: Tensor, y: Tensor, rz: Tensor, rot: tuple[Vec3, Vec3, Vec3], Ks: Tensor, width: int, height: int
) -> tuple[tuple[Tensor, Tensor], Vec3, Vec3]:
    """Pixel centres, and the rows of T = J R that carry camera rotations to pixel offsets.

    J is the Jacobian of the pinhole map at the centre, frozen at 1.3× the field of view.

    Args:
        x: camera-space x. [C, N]
        y: camera-space y. [C, N]
        rz: 1 / depth (1 where culled). [C, N]
        rot: rows of each camera's rotation, components [C, 1].
        Ks: pinhole intrinsics. [C, 3, 3]
        width: image width in pixels.
        height: image height in pixels.

    Returns:
        Pixel centre (x, y), each [C, N], and the two rows of T, components [C, N].
    """
    fx, fy, cx, cy = Ks[:, 0, 0, None], Ks[:, 1, 1, None], Ks[:, 0, 2, None], Ks[:, 1, 2, None]  # [C, 1]
    lim_x, lim_y = FOV_MARGIN * 0.5 * width / fx, FOV_MARGIN * 0.5 * height / fy
    u = torch.clamp(x * rz, min=-cx / fx - lim_x, max=(width - cx) / fx + lim_x)  # [C, N]
    v = torch.clamp(y * rz, min=-cy / fy - lim_y, max=(height - cy) / fy + lim_y)  # [C, N]
    # J = [[fx/z, 0, -fx·u/z], [0, fy/z, -fy·v/z]]; its zeros make each row of T = J R a
    # sum of two camera rows.
    ja, jb, jc, jd = fx * rz, -fx * u * rz, fy * rz, -fy * v * rz
    t0 = tuple(ja * rot[0][k] + jb * rot[2][k] for k in range(3))
    t1 = tuple(jc * rot[1][k] + jd * rot[2][k] for k in range(3))
    return (fx * x * rz + cx, fy * y * rz + cy), t0, t1


def project_gaussians(
    means: Tensor,
    quats: Optional[Tensor],
    scales: Optional[Tensor],
    covars: Optional[Tensor],
    opacities: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    antialiased: bool = False,
) -> Projection:
    """Projects world-space Gaussians into every camera and culls the invisible ones.

    The 2D covariance is ``T Σ Tᵀ`` with ``T = J R`` (see ``pinhole``). Culled:
    centre nearer than ``near_plane`` or beyond ``far_plane``, a 2D covariance that is
    not positive definite, an opacity below 1/255, or a screen box off the image.

    Args:
        means: world-space centres. [N, 3]
        quats: rotations, wxyz; None when ``covars`` is given. [N, 4]
        scales: activated scales; None when ``covars`` is given. [N, 3]
        covars: precomputed world covariances, used instead of quats and scales. [N, 3, 3]
        opacities: activated opacities in [0, 1]. [N]
        viewmats: world-to-camera transforms. [C, 4, 4]
        Ks: pinhole intrinsics. [C, 3, 3]
        width: image width in pixels.
        height: image height in pixels.
        near_plane: nearest visible depth.
        far_plane: farthest visible depth.
        eps2d: variance in pixels² added to every 2D covariance (a low-pass filter).
        antialiased: scale opacities so the filter keeps each Gaussian's integral (Mip-Splatting).

    Returns:
        The screen-space Gaussians.
    """
    (x, y, depths), rot = camera_frame(means, viewmats)
    in_depth = (depths >= near_plane) & (depths <= far_plane) & (depths > 0)
    # Culled Gaussians still flow through autograd (with zero upstream gradient), so
    # they must not divide by zero and turn that zero into NaN.
    rz = 1.0 / torch.where(in_depth, depths, torch.ones_like(depths))
    (mx, my), t0, t1 = pinhole(x, y, rz, rot, Ks, width, height)
    xx, xy, yy = ewa_covariance(t0, t1, quats, scales, covars)
    det_raw = xx * yy - xy * xy  # [C, N]
    xx, yy = xx + eps2d, yy + eps2d
    det = xx * yy - xy * xy
    inv_det = 1.0 / torch.where(det > 0, det, torch.ones_like(det))
    means2d = interleave(mx, my)  # [C, N, 2]
    conics = interleave(yy * inv_det, -xy * inv_det, xx * inv_det)  # [C, N, 3]
    opac = opacities[None, :].expand_as(depths)  # [C, N]
    compensations = None
    if antialiased:
        # sqrt(det Σ / det(Σ + εI)); clamped below so the sqrt has a finite slope.
        compensations = torch.sqrt((det_raw * inv_det).clamp_min(1e-20))
        opac = opac * compensations
    valid = in_depth & (det > 0)
    radii = screen_radii(mx.detach(), my.detach(), xx.detach(), yy.detach(), opac.detach(), valid, width, height)
    return Projection(means2d, conics, depths, radii, opac, compensations)


@torch.no_grad()
def screen_radii(
    x: Tensor, y: Tensor, var_x: Tensor, var_y: Tensor, opacities: Tensor, valid: Tensor, width: int, height: int
) -> Tensor:
    """Half extents of the screen box outside which a Gaussian's alpha is below 1/255.

    The box is opacity-aware: a faint Gaussian reaches ``sqrt(2 ln(o / α_min))`` standard
    deviations before its alpha drops under the threshold, never more than 3.33.
    Non-finite centres or variances are culled: every comparison with NaN is false.

    Args:
        x: pixel-space centre x. [C, N]
        y: pixel-space centre y. [C, N]
        var_x: 2D variance along x, filter included. [C, N]
        var_y: 2D variance along y, filter included. [C, N]
        opacities: effective opacities. [C, N]
        valid: Gaussians not culled already. [C, N]
        width: image width in pixels.
        height: image height in pixels.

    Returns:
        Radii in pixels, 0 where culled. [C, N, 2] int32
    """
    extent = torch.sqrt(2.0 * torch.log(opacities.clamp_min(ALPHA_MIN) / ALPHA_MIN)).clamp(max=MAX_EXTENT)
    # An infinite variance covers every tile; 2^30 keeps it an int32.
    rx = torch.ceil(extent * var_x.clamp_min(0).sqrt()).clamp(max=2.0**30)
    ry = torch.ceil(extent * var_y.clamp_min(0).sqrt()).clamp(max=2.0**30)
    visible = valid & (opacities >= ALPHA_MIN) & ((rx > 0) | (ry > 0))
    visible &= (x + rx > 0) & (x - rx < width) & (y + ry > 0) & (y - ry < height)
    return interleave(torch.where(visible, rx, 0.0), torch.where(visible, ry, 0.0)).to(torch.int32)


def interleave(*cols: Tensor) -> Tensor:
    """Stacks same-shape tensors along a new last dimension (differentiable).

    Faster on CPU than ``torch.stack(dim=-1)``, whose strided copy kernel is slow.

    Returns:
        The stacked tensor. [..., len(cols)]
    """
    out = cols[0].new_empty(*cols[0].shape, len(cols))
    for i, col in enumerate(cols):
        out[..., i] = col
    return out


def campos_from_viewmats(viewmats: Tensor) -> Tensor:
    """Camera centres in world space, from the inverse view matrices (as gsplat does, so
    that gradients agree with it even when an optimiser leaves R slightly non-orthonormal).

    Args:
        viewmats: world-to-camera transforms. [C, 4, 4]

    Returns:
        Camera centres. [C, 3]
    """
    return torch.linalg.inv(viewmats)[:, :3, 3]
