"""Rotation conversions shared by every component. Quaternions are wxyz throughout."""

from __future__ import annotations

import torch
from torch import Tensor


def quat_to_rotmat(q: Tensor) -> Tensor:
    """Rotation matrices of (not necessarily unit) quaternions.

    Args:
        q: quaternions, wxyz. [..., 4]

    Returns:
        Rotation matrices. [..., 3, 3]
    """
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def rotmat_to_quat(R: Tensor) -> Tensor:
    """Unit quaternions (wxyz, w ≥ 0) of rotation matrices, stable for every angle.

    Args:
        R: rotation matrices. [..., 3, 3]

    Returns:
        Quaternions. [..., 4]
    """
    m = R.reshape(*R.shape[:-2], 9)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m.unbind(-1)
    # Four candidate solutions; each is accurate where its denominator is large.
    cands = torch.stack(
        [
            torch.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], -1),
            torch.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
            torch.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
            torch.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
        ],
        dim=-2,
    )  # [..., 4, 4]
    diag = torch.stack([m00 + m11 + m22, m00, m11, m22], -1)  # [..., 4]
    best = diag.argmax(-1, keepdim=True)  # [..., 1]
    q = torch.gather(cands, -2, best[..., None].expand(*best.shape, 4)).squeeze(-2)  # [..., 4]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.where(q[..., :1] < 0, -q, q)


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a ⊗ b (rotation b first, then a).

    Args:
        a: quaternions, wxyz. [..., 4]
        b: quaternions, wxyz. [..., 4]

    Returns:
        Products, wxyz. [..., 4]
    """
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def axis_angle_to_rotmat(v: Tensor) -> Tensor:
    """Rodrigues' formula, smooth at zero angle.

    Args:
        v: axis-angle vectors (axis × angle in radians). [..., 3]

    Returns:
        Rotation matrices. [..., 3, 3]
    """
    theta2 = (v * v).sum(-1, keepdim=True)[..., None]  # [..., 1, 1]
    theta = theta2.clamp_min(1e-24).sqrt()
    small = theta2 < 1e-8
    # Taylor series below 1e-4 rad keeps the gradient exact at the identity.
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-24))
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*v.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def rotmat_to_6d(R: Tensor) -> Tensor:
    """The continuous 6-d representation of Zhou et al. (as PyTorch3D and HUGS store it):
    the first two rows of each matrix. [..., 3, 3] -> [..., 6]"""
    return R[..., :2, :].reshape(*R.shape[:-2], 6)


def rot6d_to_rotmat(d6: Tensor) -> Tensor:
    """Rotation matrices from the 6-d representation by Gram-Schmidt, the rows b1, b2 and
    b1 × b2 (PyTorch3D's ``rotation_6d_to_matrix``). [..., 6] -> [..., 3, 3]"""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    return torch.stack([b1, b2, torch.cross(b1, b2, dim=-1)], -2)
