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

from avatarkit.rotations import quat_to_rotmat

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


def covariance_from_quat_scale(quats: Tensor, scales: Tensor) -> Tensor:
    """3D covariances Σ = R S Sᵀ Rᵀ.

    Args:
        quats: rotations, wxyz, not necessarily unit. [N, 4]
        scales: standard deviations along the rotated axes (linear). [N, 3]

    Returns:
        Covariances. [N, 3, 3]
    """
    m = quat_to_rotmat(quats) * scales[:, None, :]  # [N, 3, 3]
    # Broadcast-and-sum rather than ``@``: batched 3×3 matmuls are slow on CPU.
    return (m[:, :, None, :] * m[:, None, :, :]).sum(-1)


def camera_means(means: Tensor, viewmats: Tensor) -> Tensor:
    """Centres in every camera's frame.

    Args:
        means: world-space centres. [N, 3]
        viewmats: world-to-camera transforms. [C, 4, 4]

    Returns:
        Camera-space centres. [C, N, 3]
    """
    rot, trans = viewmats[:, :3, :3], viewmats[:, :3, 3]  # [C, 3, 3], [C, 3]
    return (rot[:, None, :, :] * means[None, :, None, :]).sum(-1) + trans[:, None, :]


def ewa_project(
    means_c: Tensor, covars: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int, z: Tensor
) -> tuple[Tensor, Tensor]:
    """Pinhole projection of centres and the first-order (EWA) projection of covariances.

    The 2D covariance is ``T Σ Tᵀ`` with ``T = J R``: the Jacobian of the pinhole map at
    the centre times the camera rotation, so Σ goes to the image in one 2×3 step.

    Args:
        means_c: camera-space centres. [C, N, 3]
        covars: world-space covariances. [N, 3, 3]
        viewmats: world-to-camera transforms. [C, 4, 4]
        Ks: pinhole intrinsics. [C, 3, 3]
        width: image width in pixels.
        height: image height in pixels.
        z: depths safe to divide by (culled ones replaced by 1). [C, N]

    Returns:
        Pixel-space centres [C, N, 2] and 2D covariances as (xx, xy, yy) [C, N, 3].
    """
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]  # [C, 1]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]  # [C, 1]
    x, y = means_c[..., 0], means_c[..., 1]  # [C, N]
    rz = 1.0 / z
    lim_x = FOV_MARGIN * 0.5 * width / fx
    lim_y = FOV_MARGIN * 0.5 * height / fy
    tx = z * torch.clamp(x * rz, min=-cx / fx - lim_x, max=(width - cx) / fx + lim_x)  # [C, N]
    ty = z * torch.clamp(y * rz, min=-cy / fy - lim_y, max=(height - cy) / fy + lim_y)  # [C, N]
    # J = [[ja, 0, jb], [0, jc, jd]]; its zeros make the rows of T = J R two sums each.
    ja, jb = fx * rz, -fx * tx * rz * rz
    jc, jd = fy * rz, -fy * ty * rz * rz
    rot = viewmats[:, None, :3, :3]  # [C, 1, 3, 3]
    t0 = ja[..., None] * rot[..., 0, :] + jb[..., None] * rot[..., 2, :]  # [C, N, 3]
    t1 = jc[..., None] * rot[..., 1, :] + jd[..., None] * rot[..., 2, :]  # [C, N, 3]
    s0 = (t0[..., :, None] * covars).sum(-2)  # row 0 of T Σ. [C, N, 3]
    s1 = (t1[..., :, None] * covars).sum(-2)  # row 1 of T Σ. [C, N, 3]
    cov2d = torch.stack([(s0 * t0).sum(-1), (s0 * t1).sum(-1), (s1 * t1).sum(-1)], dim=-1)  # [C, N, 3]
    means2d = torch.stack([fx * x * rz + cx, fy * y * rz + cy], dim=-1)  # [C, N, 2]
    return means2d, cov2d


def project_gaussians(
    means: Tensor,
    covars: Tensor,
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

    Culled: centre nearer than ``near_plane`` or beyond ``far_plane``, a 2D covariance
    that is not positive definite, an opacity below 1/255, or a screen box entirely
    off the image.

    Args:
        means: world-space centres. [N, 3]
        covars: world-space covariances. [N, 3, 3]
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
    means_c = camera_means(means, viewmats)
    depths = means_c[..., 2]  # [C, N]
    in_depth = (depths >= near_plane) & (depths <= far_plane) & (depths > 0)
    # Culled Gaussians still flow through autograd (with zero upstream gradient), so
    # they must not divide by zero and turn that zero into NaN.
    z = torch.where(in_depth, depths, torch.ones_like(depths))
    means2d, cov2d = ewa_project(means_c, covars, viewmats, Ks, width, height, z)
    det_raw = cov2d[..., 0] * cov2d[..., 2] - cov2d[..., 1] ** 2  # [C, N]
    xx, yy = cov2d[..., 0] + eps2d, cov2d[..., 2] + eps2d
    det = xx * yy - cov2d[..., 1] ** 2  # [C, N]
    det_safe = torch.where(det > 0, det, torch.ones_like(det))
    conics = torch.stack([yy / det_safe, -cov2d[..., 1] / det_safe, xx / det_safe], dim=-1)  # [C, N, 3]
    opac = opacities[None, :].expand_as(depths)  # [C, N]
    compensations = None
    if antialiased:
        # sqrt(det Σ / det(Σ + εI)); clamped below so the sqrt has a finite slope.
        compensations = torch.sqrt((det_raw / det_safe).clamp_min(1e-20))
        opac = opac * compensations
    valid = in_depth & (det > 0)
    radii = screen_radii(means2d.detach(), torch.stack([xx, yy], -1).detach(), opac.detach(), valid, width, height)
    return Projection(means2d, conics, depths, radii, opac, compensations)


@torch.no_grad()
def screen_radii(
    means2d: Tensor, var2d: Tensor, opacities: Tensor, valid: Tensor, width: int, height: int
) -> Tensor:
    """Half extents of the screen box outside which a Gaussian's alpha is below 1/255.

    The box is opacity-aware: a faint Gaussian reaches ``sqrt(2 ln(o / α_min))`` standard
    deviations before its alpha drops under the threshold, never more than 3.33.

    Args:
        means2d: pixel-space centres. [C, N, 2]
        var2d: 2D variances along x and y, filter included. [C, N, 2]
        opacities: effective opacities. [C, N]
        valid: Gaussians not culled already. [C, N]
        width: image width in pixels.
        height: image height in pixels.

    Returns:
        Radii in pixels, 0 where culled. [C, N, 2] int32
    """
    visible = valid & (opacities >= ALPHA_MIN)
    extent = torch.sqrt(2.0 * torch.log(opacities.clamp_min(ALPHA_MIN) / ALPHA_MIN)).clamp(max=MAX_EXTENT)
    r = torch.ceil(extent[..., None] * var2d.clamp_min(0).sqrt())  # [C, N, 2]
    r = torch.where(torch.isfinite(r), r, torch.zeros_like(r))
    x, y = means2d.unbind(-1)
    on_screen = (x + r[..., 0] > 0) & (x - r[..., 0] < width) & (y + r[..., 1] > 0) & (y - r[..., 1] < height)
    visible &= on_screen & (r > 0).any(-1) & torch.isfinite(means2d).all(-1)
    return torch.where(visible[..., None], r, torch.zeros_like(r)).to(torch.int32)


def campos_from_viewmats(viewmats: Tensor) -> Tensor:
    """Camera centres in world space, from the inverse view matrices (as gsplat does, so
    that gradients agree with it even when an optimiser leaves R slightly non-orthonormal).

    Args:
        viewmats: world-to-camera transforms. [C, 4, 4]

    Returns:
        Camera centres. [C, 3]
    """
    return torch.linalg.inv(viewmats)[:, :3, 3]
