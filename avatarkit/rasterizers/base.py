"""The rasterizer contract, its registry and the ``rasterize`` entry point.

``rasterize`` mirrors ``gsplat.rasterization`` (v1.5) argument for argument, so code
written for gsplat switches with one import. The ``torch`` backend composes the
differentiable projection of ``projection.py`` with its own pixel stage
(``TwoStageRasterizer``); the ``cpu`` backend runs the same rules in numba kernels.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from typing import Any, Optional

import torch
from torch import Tensor

from avatarkit.errors import AvatarkitError
from avatarkit.rasterizers.binning import TileBins, tile_grid
from avatarkit.rasterizers.projection import (
    Projection,
    campos_from_viewmats,
    project_gaussians,
)
from avatarkit.rasterizers.sh import sh_to_rgb
from avatarkit.registry import Registry

RENDER_MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")
RASTERIZE_MODES = ("classic", "antialiased")


class Rasterizer:
    """A backend: called like ``rasterize`` without ``backend``; returns (colors, alphas, meta).

    Args:
        config: the backend's settings.
    """

    @dataclass(frozen=True)
    class Config:
        pass

    def __init__(self, config: Optional[Any] = None):
        self.config = self.Config() if config is None else config

    def __call__(self, means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kwargs):
        raise NotImplementedError(f"{type(self).__name__} does not implement __call__")


RASTERIZERS: Registry[Rasterizer] = Registry("rasterizer", Rasterizer)


class TwoStageRasterizer(Rasterizer):
    """A backend that reuses the shared projection and brings its own pixel stage."""

    def __call__(
        self,
        means: Tensor,
        quats: Optional[Tensor],
        scales: Optional[Tensor],
        opacities: Tensor,
        colors: Tensor,
        viewmats: Tensor,
        Ks: Tensor,
        width: int,
        height: int,
        near_plane: float = 0.01,
        far_plane: float = 1e10,
        eps2d: float = 0.3,
        sh_degree: Optional[int] = None,
        backgrounds: Optional[Tensor] = None,
        render_mode: str = "RGB",
        rasterize_mode: str = "classic",
        covars: Optional[Tensor] = None,
        tile_size: int = 16,
    ) -> tuple[Tensor, Tensor, dict[str, Any]]:
        """Renders C images; see :func:`rasterize` for the arguments."""
        check_inputs(means, quats, scales, opacities, viewmats, Ks, render_mode, rasterize_mode, covars)
        proj = project_gaussians(
            means, None if covars is not None else quats, None if covars is not None else scales, covars,
            opacities, viewmats, Ks, width, height, near_plane, far_plane, eps2d,
            antialiased=rasterize_mode == "antialiased",
        )  # fmt: skip
        feats = per_camera_colors(colors, sh_degree, means, viewmats, render_mode)
        feats, bgs = add_depth_channel(render_mode, feats, proj.depths, backgrounds)
        render, alphas, bins = self.rasterize_to_pixels(proj, feats, bgs, width, height, tile_size)
        if render_mode in ("ED", "RGB+ED"):
            # Expected depth: accumulated depth over accumulated opacity.
            render = torch.cat([render[..., :-1], render[..., -1:] / alphas.clamp_min(1e-10)], dim=-1)
        return render, alphas, build_meta(proj, bins, width, height, tile_size)

    def rasterize_to_pixels(
        self, proj: Projection, colors: Tensor, backgrounds: Optional[Tensor], width: int, height: int, tile_size: int
    ) -> tuple[Tensor, Tensor, TileBins]:
        """Bins, sorts and composites the projected Gaussians front to back.

        Args:
            proj: the screen-space Gaussians; ``proj.means2d`` must stay in the graph.
            colors: per-camera features to blend. [C, N, D]
            backgrounds: colour behind everything, or None for black. [C, D]
            width: image width in pixels.
            height: image height in pixels.
            tile_size: tile side in pixels.

        Returns:
            Colours [C, H, W, D], alphas [C, H, W, 1] and the tile intersections.
        """
        raise NotImplementedError(f"{type(self).__name__} has no pixel stage")


def check_inputs(means, quats, scales, opacities, viewmats, Ks, render_mode, rasterize_mode, covars) -> None:
    """Fails with one line naming the bad argument."""
    if render_mode not in RENDER_MODES:
        raise AvatarkitError(f"render_mode {render_mode!r} is not one of {RENDER_MODES}")
    if rasterize_mode not in RASTERIZE_MODES:
        raise AvatarkitError(f"rasterize_mode {rasterize_mode!r} is not one of {RASTERIZE_MODES}")
    if means.dim() != 2 or means.shape[-1] != 3:
        raise AvatarkitError(f"means must be [N, 3], got {list(means.shape)}")
    n = means.shape[0]
    if covars is None and (quats is None or scales is None):
        raise AvatarkitError("give either covars or both quats and scales")
    if covars is None and (quats.shape != (n, 4) or scales.shape != (n, 3)):
        raise AvatarkitError(f"quats must be [{n}, 4] and scales [{n}, 3], got {list(quats.shape)}, {list(scales.shape)}")
    if covars is not None and covars.shape != (n, 3, 3):
        raise AvatarkitError(f"covars must be [{n}, 3, 3], got {list(covars.shape)}")
    if opacities.shape != (n,):
        raise AvatarkitError(f"opacities must be [{n}], got {list(opacities.shape)}")
    if viewmats.dim() != 3 or viewmats.shape[1:] != (4, 4) or Ks.shape != (viewmats.shape[0], 3, 3):
        raise AvatarkitError(f"viewmats must be [C, 4, 4] and Ks [C, 3, 3], got {list(viewmats.shape)}, {list(Ks.shape)}")


def per_camera_colors(
    colors: Tensor, sh_degree: Optional[int], means: Tensor, viewmats: Tensor, render_mode: str
) -> Optional[Tensor]:
    """Colours per camera: as given, or evaluated from SH along each camera's view rays.

    Args:
        colors: features [N, D] or [C, N, D], or SH coefficients [N, K, 3] or [C, N, K, 3].
        sh_degree: None for precomputed features, else the SH degree to evaluate.
        means: world-space centres. [N, 3]
        viewmats: world-to-camera transforms. [C, 4, 4]
        render_mode: depth-only modes need no colours.

    Returns:
        Features, or None in depth-only modes. [C, N, D]
    """
    if render_mode in ("D", "ED"):
        return None
    C, N = viewmats.shape[0], means.shape[0]
    if sh_degree is None:
        if colors.dim() == 2 and colors.shape[0] == N:
            return colors[None].expand(C, -1, -1)
        if colors.dim() == 3 and colors.shape[:2] == (C, N):
            return colors
        raise AvatarkitError(f"colors must be [{N}, D] or [{C}, {N}, D] without sh_degree, got {list(colors.shape)}")
    if colors.dim() == 3 and colors.shape[0] == N and colors.shape[-1] == 3:
        colors = colors[None].expand(C, -1, -1, -1)
    elif not (colors.dim() == 4 and colors.shape[:2] == (C, N) and colors.shape[-1] == 3):
        raise AvatarkitError(f"SH colors must be [{N}, K, 3] or [{C}, {N}, K, 3], got {list(colors.shape)}")
    dirs = means[None, :, :] - campos_from_viewmats(viewmats)[:, None, :]  # [C, N, 3]
    return sh_to_rgb(sh_degree, dirs, colors)


def add_depth_channel(
    render_mode: str, colors: Optional[Tensor], depths: Tensor, backgrounds: Optional[Tensor]
) -> tuple[Tensor, Optional[Tensor]]:
    """Appends camera depth as the last feature for the depth render modes, as gsplat does.

    Args:
        render_mode: one of ``RENDER_MODES``.
        colors: per-camera features, None in depth-only modes. [C, N, D]
        depths: camera-space z. [C, N]
        backgrounds: colour behind everything, or None. [C, D]

    Returns:
        Features to blend [C, N, D'] and matching backgrounds [C, D'] (depth background 0).
    """
    if render_mode == "RGB":
        return colors, backgrounds
    zeros = None if backgrounds is None else backgrounds.new_zeros(backgrounds.shape[0], 1)  # [C, 1]
    if render_mode in ("D", "ED"):
        return depths[..., None], zeros
    bgs = None if backgrounds is None else torch.cat([backgrounds, zeros], -1)  # [C, D + 1]
    return torch.cat([colors, depths[..., None]], -1), bgs


def build_meta(proj: Projection, bins: TileBins, width: int, height: int, tile_size: int) -> dict[str, Any]:
    """The gsplat-compatible ``meta`` dict (non-packed layout)."""
    tw, th = tile_grid(width, height, tile_size)
    return {
        "camera_ids": None,
        "gaussian_ids": None,
        "radii": proj.radii,
        "means2d": proj.means2d,
        "depths": proj.depths,
        "conics": proj.conics,
        "opacities": proj.opacities,
        "compensations": proj.compensations,
        "tile_width": tw,
        "tile_height": th,
        "tiles_per_gauss": bins.tiles_per_gauss,
        "isect_ids": bins.isect_ids,
        "flatten_ids": bins.flatten_ids,
        "isect_offsets": bins.isect_offsets,
        "width": width,
        "height": height,
        "tile_size": tile_size,
        "n_cameras": proj.depths.shape[0],
    }


def default_backend() -> str:
    """"gsplat" where CUDA and gsplat are both available, else the numba "cpu" backend."""
    if torch.cuda.is_available() and importlib.util.find_spec("gsplat") is not None:
        return "gsplat"
    return "cpu"


_instances: dict[str, Rasterizer] = {}


def rasterize(
    means: Tensor,
    quats: Optional[Tensor],
    scales: Optional[Tensor],
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    sh_degree: Optional[int] = None,
    backgrounds: Optional[Tensor] = None,
    render_mode: str = "RGB",
    rasterize_mode: str = "classic",
    covars: Optional[Tensor] = None,
    tile_size: int = 16,
    backend: Optional[str] = None,
) -> tuple[Tensor, Tensor, dict[str, Any]]:
    """Renders 3D Gaussians into C pinhole cameras, differentiably (gsplat's signature).

    Args:
        means: world-space centres. [N, 3]
        quats: rotations, wxyz, not necessarily unit; unused when ``covars`` is given. [N, 4]
        scales: activated (linear) standard deviations; unused when ``covars`` is given. [N, 3]
        opacities: activated opacities in [0, 1]. [N]
        colors: features [N, D] or [C, N, D]; with ``sh_degree``, SH coefficients [N, K, 3] or [C, N, K, 3].
        viewmats: world-to-camera transforms, OpenCV axes. [C, 4, 4]
        Ks: pinhole intrinsics. [C, 3, 3]
        width: image width in pixels.
        height: image height in pixels.
        near_plane: Gaussians nearer than this are culled.
        far_plane: Gaussians farther than this are culled.
        eps2d: pixel² variance added to every screen-space covariance.
        sh_degree: evaluate ``colors`` as SH of this degree (0 to 3); None for precomputed colours.
        backgrounds: colour behind everything; None for black. [C, D]
        render_mode: "RGB", "D" (accumulated depth), "ED" (depth over alpha), "RGB+D" or "RGB+ED".
        rasterize_mode: "classic", or "antialiased" for Mip-Splatting opacity compensation.
        covars: precomputed world-space covariances, used instead of quats and scales. [N, 3, 3]
        tile_size: tile side in pixels.
        backend: a registered rasterizer name; None for :func:`default_backend`.

    Returns:
        Colours [C, H, W, D], alphas [C, H, W, 1] and a gsplat-style ``meta`` dict whose
        ``means2d`` [C, N, 2] is a non-leaf tensor (call ``retain_grad()`` to read its
        gradient for densification).
    """
    name = default_backend() if backend is None else backend
    if name not in _instances:
        _instances[name] = RASTERIZERS.build({"name": name})
    return _instances[name](
        means, quats, scales, opacities, colors, viewmats, Ks, width, height,
        near_plane=near_plane, far_plane=far_plane, eps2d=eps2d, sh_degree=sh_degree,
        backgrounds=backgrounds, render_mode=render_mode, rasterize_mode=rasterize_mode,
        covars=covars, tile_size=tile_size,
    )  # fmt: skip
