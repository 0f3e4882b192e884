"""Real spherical harmonics up to degree 3, in the sign convention 3DGS checkpoints use."""

from __future__ import annotations

import torch
from torch import Tensor

from avatarkit.errors import AvatarkitError

# Normalisation constants of the real SH basis, band by band (they follow from the
# definition Y_lm = N_lm P_lm(cos θ) trig(mφ); 3DGS folds the Condon-Shortley signs in).
_C0 = 0.28209479177387814
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (
    -0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
    -0.4570457994644658, 1.445305721320277, -0.5900435899266435,
)  # fmt: skip


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """The first (degree + 1)² real SH basis functions at unit directions.

    Args:
        degree: highest band, 0 to 3.
        dirs: unit view directions. [..., 3]

    Returns:
        Basis values. [..., (degree + 1)²]
    """
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, _C0)]
    if degree >= 1:
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [
            _C2[0] * x * y,
            _C2[1] * y * z,
            _C2[2] * (2 * zz - xx - yy),
            _C2[3] * x * z,
            _C2[4] * (xx - yy),
        ]
    if degree >= 3:
        out += [
            _C3[0] * y * (3 * xx - yy),
            _C3[1] * x * y * z,
            _C3[2] * y * (4 * zz - xx - yy),
            _C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            _C3[4] * x * (4 * zz - xx - yy),
            _C3[5] * z * (xx - yy),
            _C3[6] * x * (xx - 3 * yy),
        ]
    return torch.stack(out, dim=-1)


def sh_to_rgb(degree: int, dirs: Tensor, coeffs: Tensor) -> Tensor:
    """View-dependent colour, ``max(SH(dirs) · coeffs + 0.5, 0)`` as 3DGS renders it.

    Args:
        degree: SH degree to evaluate, 0 to 3; only the first (degree + 1)² coefficients are read.
        dirs: view directions, camera centre to Gaussian, not necessarily unit. [..., 3]
        coeffs: SH coefficients per colour channel. [..., K, 3]

    Returns:
        Colours. [..., 3]
    """
    if not 0 <= degree <= 3:
        raise AvatarkitError(f"sh_degree must be 0..3, got {degree}")
    k = (degree + 1) ** 2
    if coeffs.shape[-2] < k:
        raise AvatarkitError(f"sh_degree {degree} needs {k} coefficients per channel, got {coeffs.shape[-2]}")
    unit = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # [..., 3]
    basis = sh_basis(degree, unit)  # [..., k]
    rgb = (basis.unsqueeze(-1) * coeffs[..., :k, :]).sum(-2)  # [..., 3]
    return (rgb + 0.5).clamp_min(0.0)
