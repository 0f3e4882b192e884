"""The rasterizer contract, its registry and the ``rasterize`` entry point.

``rasterize`` mirrors ``gsplat.rasterization`` (v1.5) argument for argument, so code
written for gsplat switches with one import. The ``torch`` backend composes the
differentiable projection of ``projection.py`` with its own pixel stage
(``TwoStageRasterizer``); the ``cpu`` backend runs the same rules in numba kernels.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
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


@dataclass(frozen=True)
class RasterSettings:
    """How Gaussians become pixels, apart from the Gaussians and the cameras: given once and
    held by whoever renders (pytorch3d's ``raster_settings``). The defaults are gsplat's.

    Attributes:
        near_plane: Gaussians nearer than this are culled.
        far_plane: Gaussians farther than this are culled.
        eps2d: pixel² variance added to every screen-space covariance.
        render_mode: "RGB", "D" (accumulated depth), "ED" (depth over alpha), "RGB+D" or "RGB+ED".
        rasterize_mode: "classic", or "antialiased" for Mip-Splatting opacity compensation.
        tile_size: tile side in pixels.
    """

    near_plane: float = 0.01
    far_plane: float = 1e10
    eps2d: float = 0.3
    render_mode: str = "RGB"
    rasterize_mode: str = "classic"
    tile_size: int = 16

    def __post_init__(self) -> None:
        if self.render_mode not in RENDER_MODES:
            raise AvatarkitError(f"render_mode {self.render_mode!r} is not one of {RENDER_MODES}")
        if self.rasterize_mode not in RASTERIZE_MODES:
            raise AvatarkitError(f"rasterize_mode {self.rasterize_mode!r} is not one of {RASTERIZE_MODES}")


@dataclass
class RasterInputs:
    """What one render draws: the Gaussians, the cameras, the image size and the colours.

    The fields are :func:`rasterize`'s arguments of the same names (shapes there).
    """

    means: Tensor  # [N, 3]
    quats: Optional[Tensor]  # [N, 4]
    scales: Optional[Tensor]  # [N, 3]
    opacities: Tensor  # [N]
    colors: Tensor  # [N, D], [C, N, D] or SH [N, K, 3], [C, N, K, 3]
    viewmats: Tensor  # [C, 4, 4]
    Ks: Tensor  # [C, 3, 3]
    width: int
    height: int
    sh_degree: Optional[int] = None
    backgrounds: Optional[Tensor] = None  # [C, D]
    covars: Optional[Tensor] = None  # [N, 3, 3]


@dataclass
class RenderMeta:
    """What a render knows besides its pixels (gsplat's ``meta``, non-packed layout).

    Attributes:
        radii: screen radii in pixels, 0 where culled. [C, N, 2] int32
        means2d: screen-space centres, in the graph (``retain_grad()`` for densification). [C, N, 2]
        depths: camera-space z. [C, N]
        conics: inverse screen covariances (a, b, c). [C, N, 3]
        opacities: opacities as composited (antialiasing compensation applied). [C, N]
        compensations: Mip-Splatting's opacity factors, or None (classic). [C, N]
        tiles_per_gauss, isect_ids, flatten_ids, isect_offsets: the tile intersections.
        width, height, tile_size, tile_width, tile_height, n_cameras: the image and tile grid.
        camera_ids, gaussian_ids: packed mode's indices (gsplat ``packed=True``), else None.
    """

    radii: Tensor
    means2d: Tensor
    depths: Tensor
    conics: Tensor
    opacities: Tensor
    compensations: Optional[Tensor]
    tiles_per_gauss: Tensor
    isect_ids: Tensor
    flatten_ids: Tensor
    isect_offsets: Tensor
    width: int
    height: int
    tile_size: int
    tile_width: int
    tile_height: int
    n_cameras: int
    camera_ids: Optional[Tensor] = None
    gaussian_ids: Optional[Tensor] = None

    @classmethod
    def from_gsplat(cls, meta: dict[str, Any]) -> RenderMeta:
        """The fields of a ``gsplat.rasterization`` meta dict (its other keys are left out)."""
        names = [f.name for f in fields(cls)]
        return cls(**{k: meta.get(k) for k in names})

    def as_dict(self) -> dict[str, Any]:
        """gsplat's meta dict."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class RenderOutput:
    """C rendered images.

    Attributes:
        colors: blended features, None in the depth-only modes. [C, H, W, D]
        depths: accumulated ("D") or expected ("ED") depth, None in "RGB" mode. [C, H, W, 1]
        alphas: accumulated opacity. [C, H, W, 1]
        meta: the projection and tile intersections.
    """

    colors: Optional[Tensor]
    depths: Optional[Tensor]
    alphas: Tensor
    meta: RenderMeta

    @classmethod
    def split(cls, render: Tensor, alphas: Tensor, meta: RenderMeta, render_mode: str) -> RenderOutput:
        """From a render whose last channel is depth in the depth modes, as gsplat returns it."""
        if render_mode == "RGB":
            return cls(render, None, alphas, meta)
        if render_mode in ("D", "ED"):
            return cls(None, render, alphas, meta)
        return cls(render[..., :-1], render[..., -1:], alphas, meta)

    def as_gsplat(self) -> tuple[Tensor, Tensor, dict[str, Any]]:
        """gsplat's (render, alphas, meta): depth as the last channel of the render."""
        parts = [t for t in (self.colors, self.depths) if t is not None]
        return (parts[0] if len(parts) == 1 else torch.cat(parts, -1)), self.alphas, self.meta.as_dict()


class Rasterizer:
    """A backend: renders Gaussians into C pinhole cameras (see :func:`rasterize` for the arguments).

    Args:
        config: the backend's settings.
    """

    @dataclass(frozen=True)
    class Config:
        pass

    def __init__(self, config: Optional[Any] = None):
        self.config = self.Config() if config is None else config

    def __call__(self, inputs: RasterInputs, settings: RasterSettings) -> RenderOutput:
        """Renders C images of ``inputs`` as ``settings`` say."""
        check_inputs(inputs)
        return self.render(inputs, settings)

    def render(self, inputs: RasterInputs, settings: RasterSettings) -> RenderOutput:
        """The backend's work, on checked inputs."""
        raise NotImplementedError(f"{type(self).__name__} does not implement render")


RASTERIZERS: Registry[Rasterizer] = Registry("rasterizer", Rasterizer)


class TwoStageRasterizer(Rasterizer):
    """A backend that reuses the shared projection and brings its own pixel stage."""

    def render(self, inputs: RasterInputs, settings: RasterSettings) -> RenderOutput:
        x, s = inputs, settings
        shape = (None, None) if x.covars is not None else (x.quats, x.scales)
        proj = project_gaussians(
            x.means, *shape, x.covars, x.opacities, x.viewmats, x.Ks, x.width, x.height, s.near_plane, s.far_plane,
            s.eps2d, antialiased=s.rasterize_mode == "antialiased",
        )  # fmt: skip
        feats = per_camera_colors(x.colors, x.sh_degree, x.means, x.viewmats, s.render_mode)
        feats, bgs = add_depth_channel(s.render_mode, feats, proj.depths, x.backgrounds)
        render, alphas, bins = self.rasterize_to_pixels(proj, feats, bgs, x.width, x.height, s.tile_size)
        if s.render_mode in ("ED", "RGB+ED"):
            # Expected depth: accumulated depth over accumulated opacity.
            render = torch.cat([render[..., :-1], render[..., -1:] / alphas.clamp_min(1e-10)], dim=-1)
        return RenderOutput.split(render, alphas, build_meta(proj, bins, x.width, x.height, s.tile_size), s.render_mode)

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


def check_inputs(inputs: RasterInputs) -> None:
    """Fails with one line naming the bad argument (the settings check themselves)."""
    means, quats, scales, opacities, covars = inputs.means, inputs.quats, inputs.scales, inputs.opacities, inputs.covars
    viewmats, Ks = inputs.viewmats, inputs.Ks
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


def build_meta(proj: Projection, bins: TileBins, width: int, height: int, tile_size: int) -> RenderMeta:
    """The render's meta from the projection and the tile intersections."""
    tw, th = tile_grid(width, height, tile_size)
    return RenderMeta(
        radii=proj.radii, means2d=proj.means2d, depths=proj.depths, conics=proj.conics, opacities=proj.opacities,
        compensations=proj.compensations, tiles_per_gauss=bins.tiles_per_gauss, isect_ids=bins.isect_ids,
        flatten_ids=bins.flatten_ids, isect_offsets=bins.isect_offsets, width=width, height=height,
        tile_size=tile_size, tile_width=tw, tile_height=th, n_cameras=proj.depths.shape[0],
    )  # fmt: skip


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
    near_plane: float = RasterSettings.near_plane,
    far_plane: float = RasterSettings.far_plane,
    eps2d: float = RasterSettings.eps2d,
    sh_degree: Optional[int] = None,
    backgrounds: Optional[Tensor] = None,
    render_mode: str = RasterSettings.render_mode,
    rasterize_mode: str = RasterSettings.rasterize_mode,
    covars: Optional[Tensor] = None,
    tile_size: int = RasterSettings.tile_size,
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
        backend: a registered rasterizer name; None for ``auto`` (the fastest for the inputs' device).

    Returns:
        Colours [C, H, W, D], alphas [C, H, W, 1] and a gsplat-style ``meta`` dict whose
        ``means2d`` [C, N, 2] is a non-leaf tensor (call ``retain_grad()`` to read its
        gradient for densification).
    """
    name = "auto" if backend is None else backend
    if name not in _instances:
        _instances[name] = RASTERIZERS.build({"name": name})
    settings = RasterSettings(near_plane, far_plane, eps2d, render_mode, rasterize_mode, tile_size)
    inputs = RasterInputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, sh_degree, backgrounds, covars)
    return _instances[name](inputs, settings).as_gsplat()
