"""Bakes a posed frame into what splat files store: quaternion + scale shapes, world-space SH.

Deformers may describe a Gaussian by a covariance (the blended LBS matrix pushed into Σ)
and may express its SH in a per-Gaussian frame, with the colour computed outside the
rasterizer (``Gaussians.sh_frames``). A file only holds quaternions, scales and SH seen
along world directions, so both are converted here:

- a covariance goes through a symmetric eigendecomposition
  (:func:`avatarkit.gaussians.covariance_to_quat_scale`), exact whatever matrix made Σ.
- SH in per-Gaussian frames are re-expanded in world directions by least squares over a
  fixed set of directions. For orthonormal frames this is exact at every degree (each SH
  band is closed under rotations and reflections, so the rotated colour function lies in
  the span); for frames that are not orthonormal (an unnormalised LBS blend) the colour
  ``SH(normalise(frameᵀ·d))`` is not a polynomial of that degree in d and the result is
  its best fit: the worst residual is reported in :attr:`Baked.notes`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from avatarkit.gaussians import Gaussians, QuatScaleGaussians
from avatarkit.rasterizers.sh import sh_basis

#: Directions over which SH are refitted; a Fibonacci sphere, far more than the 16 unknowns.
FIT_DIRECTIONS = 256
#: Frames whose |frameᵀ·frame − I| exceeds this are treated as not orthonormal.
ORTHONORMAL_TOLERANCE = 1e-4
#: Gaussians refitted at a time (bounds the [n, S, K] basis tensor).
CHUNK = 8192


@dataclass
class Baked:
    """World-space Gaussians ready for a file: quats + linear scales + SH.

    Attributes:
        gaussians: ``means``, ``quats`` (unit wxyz), ``scales`` (linear), ``opacities``
            (activated) and ``sh`` [N, (degree+1)², 3] in world directions.
        sh_degree: SH degree of ``gaussians.sh``.
        notes: what was approximated, in words, for the command to print.
    """

    gaussians: QuatScaleGaussians
    sh_degree: int
    notes: list[str] = field(default_factory=list)


def bake(gs: Gaussians, sh_degree: int) -> Baked:
    """Converts a deformer's output into quaternion/scale shapes and world-space SH.

    Args:
        gs: world-space Gaussians of one frame, as a deformer returns them. [N, ·]
        sh_degree: the SH degree the avatar renders with.

    Returns:
        The baked Gaussians, detached, float32, on the CPU.
    """
    notes: list[str] = []
    means = gs.means.detach().cpu().double()  # [N, 3]
    quats, scales = (t.detach().cpu().double() for t in gs.quat_scale())  # [N, 4], [N, 3]
    k = (sh_degree + 1) ** 2
    if gs.sh.shape[1] < k:
        raise ValueError(f"sh_degree {sh_degree} needs {k} SH coefficients, the Gaussians have {gs.sh.shape[1]}")
    sh = gs.sh[:, :k].detach().cpu().double()  # [N, K, 3]
    if gs.sh_frames is not None:
        sh, residual, deviation = world_sh(sh, gs.sh_frames.detach().cpu().double(), sh_degree)
        if deviation > ORTHONORMAL_TOLERANCE:
            notes.append(
                f"SH frames are not orthonormal (largest |FᵀF − I| {deviation:.3g}): view-dependent colour "
                f"refitted in world directions, worst colour error {residual:.3g}"
            )
    baked = QuatScaleGaussians(
        means=means.float(),
        opacities=gs.opacities.detach().cpu().float(),
        quats=quats.float(),
        scales=scales.float(),
        sh=sh.float(),
    )
    return Baked(baked, sh_degree, notes)


def fibonacci_sphere(n: int, dtype: torch.dtype = torch.float64, device: torch.device | None = None) -> Tensor:
    """``n`` nearly uniform unit directions. [n, 3]"""
    i = torch.arange(n, dtype=dtype, device=device) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (3 - math.sqrt(5)) * i
    r = (1 - z * z).clamp_min(0).sqrt()
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1)


def world_sh(sh: Tensor, frames: Tensor, degree: int) -> tuple[Tensor, float, float]:
    """SH coefficients in world directions for SH given in per-Gaussian frames.

    The colour of a Gaussian along a world direction d is ``SH(normalise(frameᵀ·d))``;
    the returned coefficients c' satisfy ``SH(d)·c' = SH(normalise(frameᵀ·d))·c`` at every
    fitting direction (exactly for orthonormal frames).

    Args:
        sh: coefficients in the frames. [N, K, 3]
        frames: the frames, columns = axes in world space. [N, 3, 3]
        degree: SH degree, K = (degree + 1)².

    Returns:
        World coefficients [N, K, 3], the largest fitting residual of the colour, and the
        largest deviation of a frame from orthonormality.
    """
    eye = torch.eye(3, dtype=frames.dtype, device=frames.device)
    deviation = float((frames.transpose(-1, -2) @ frames - eye).abs().amax()) if len(frames) else 0.0
    dirs = fibonacci_sphere(FIT_DIRECTIONS, sh.dtype, sh.device)  # [S, 3]
    basis = sh_basis(degree, dirs)  # [S, K]
    solve = torch.linalg.pinv(basis)  # [K, S]
    out, residual = torch.empty_like(sh), 0.0
    for lo in range(0, sh.shape[0], CHUNK):
        f, c = frames[lo : lo + CHUNK], sh[lo : lo + CHUNK]
        local = torch.einsum("sj,njk->nsk", dirs, f)  # rows dᵀ·F = (Fᵀ·d)ᵀ  [n, S, 3]
        local = local / local.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        target = sh_basis(degree, local) @ c  # colour − 0.5 at each direction [n, S, 3]
        fit = solve @ target  # [n, K, 3]
        out[lo : lo + CHUNK] = fit
        if len(c):
            residual = max(residual, float((basis @ fit - target).abs().amax()))
    return out, residual, deviation
