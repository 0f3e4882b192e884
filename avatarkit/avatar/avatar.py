"""An avatar: a body model, a deformer and the Gaussians it moves, rendered per frame."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any, Mapping, Optional

import numpy as np
import torch
from torch import Tensor, nn

from avatarkit.body_models import BODY_MODELS, BodyModel, BodyModelOutput, resolve_body_config
from avatarkit.data.base import DatasetFormat, Frame
from avatarkit.data.perturbation import build_dataset
from avatarkit.deformers import DEFORMERS, Deformer
from avatarkit.errors import AvatarkitError
from avatarkit.gaussians import Gaussians, GaussianSet
from avatarkit.rasterizers.base import RasterInputs, RasterSettings, Rasterizer, RenderMeta
from avatarkit.rasterizers.sh import sh_to_rgb


@dataclass
class Render:
    """One rendered view.

    Attributes:
        rgb: colour on the background. [H, W, 3]
        alpha: accumulated opacity. [H, W, 1]
        depth: expected or accumulated depth in the depth render modes, else None. [H, W, 1]
        meta: the projection (screen means, radii ...) the densifiers read.
    """

    rgb: Tensor
    alpha: Tensor
    depth: Optional[Tensor]
    meta: RenderMeta


def body_args(params: dict[str, np.ndarray], dtype: torch.dtype) -> dict[str, Tensor]:
    """Unbatched per-timestep body parameters to batch-1 tensors."""
    return {k: torch.as_tensor(np.asarray(v), dtype=dtype).reshape(1, -1)  # cpu: callers move them to the run's device
            for k, v in params.items()}  # fmt: skip


def raster_settings(render: Mapping[str, Any]) -> RasterSettings:
    """A run's ``render`` config as the rasterizer's settings."""
    known = [f.name for f in fields(RasterSettings)]
    unknown = sorted(set(render) - set(known))
    if unknown:
        raise AvatarkitError(f"render: unknown key(s) {unknown}; expected some of {known}")
    return RasterSettings(**render)


class Avatar(nn.Module):
    """Everything needed to render the subject in any pose from any camera.

    Args:
        body: the body model.
        deformer: attaches and poses the Gaussians.
        gaussians: the trainable Gaussian set.
        sh_degree: the largest SH degree the set stores.
        rasterizer: the backend that renders it.
        settings: how it renders (the run's ``render`` config).
    """

    def __init__(self, body: BodyModel, deformer: Deformer, gaussians: GaussianSet, sh_degree: int,
                 rasterizer: Rasterizer, settings: RasterSettings):  # fmt: skip
        super().__init__()
        self.body, self.deformer, self.gaussians = body, deformer, gaussians
        self.sh_degree = sh_degree
        self.rasterizer, self.settings = rasterizer, settings

    @property
    def device(self) -> torch.device:
        """Where the Gaussians (and everything that renders them) live."""
        return next(iter(self.gaussians.params.values())).device

    def pose(self, params: dict[str, Tensor]) -> Gaussians:
        """World-space Gaussians for batch-1 body parameters."""
        return self.deform(self.body(**params))

    def deform(self, body_out: BodyModelOutput) -> Gaussians:
        """World-space Gaussians for a body model output (batch 1)."""
        return self.deformer(self.gaussians, body_out)

    def render(self, gs: Gaussians, frame: Frame, background: Tensor, image_scale: float = 1.0,
               sh_degree: Optional[int] = None, render_mode: Optional[str] = None) -> Render:  # fmt: skip
        """Renders ``gs`` through the camera of ``frame``.

        Args:
            gs: world-space Gaussians.
            frame: the camera.
            background: RGB behind the avatar. [3]
            image_scale: the image size as a fraction of the frame's.
            sh_degree: the SH degree to evaluate (training raises it step by step); None: all.
            render_mode: instead of the settings' (e.g. "RGB+ED" for colour and depth).
        """
        sh_degree = self.sh_degree if sh_degree is None else sh_degree
        settings = self.settings if render_mode is None else replace(self.settings, render_mode=render_mode)
        K, w2c, W, H = scaled_camera(frame, image_scale)
        colors = None
        if gs.sh_frames is not None:  # SH in per-Gaussian frames: colour computed here
            centre = torch.as_tensor(-w2c[:3, :3].T @ w2c[:3, 3]).to(gs.means)  # [3]
            local = torch.einsum("nij,ni->nj", gs.sh_frames, gs.means - centre)  # frameᵀ·d [N, 3]
            colors = sh_to_rgb(sh_degree, local, gs.sh)  # [N, 3]
        inputs = RasterInputs(
            means=gs.means,
            **gs.raster_shape(),
            opacities=gs.opacities,
            colors=gs.sh if colors is None else colors,
            viewmats=torch.as_tensor(w2c)[None].to(gs.means),
            Ks=torch.as_tensor(K)[None].to(gs.means),
            width=W,
            height=H,
            sh_degree=sh_degree if colors is None else None,
            backgrounds=background[None].to(gs.means),
        )
        out = self.rasterizer(inputs, settings)
        return Render(out.colors[0], out.alphas[0], None if out.depths is None else out.depths[0], out.meta)


def scaled_camera(frame: Frame, scale: float) -> tuple[np.ndarray, np.ndarray, int, int]:
    """The frame's camera for images resized by ``scale`` (pixel-corner convention)."""
    W, H = max(1, round(frame.width * scale)), max(1, round(frame.height * scale))
    K = frame.K.astype(np.float32).copy()
    K[0] *= W / frame.width
    K[1] *= H / frame.height
    return K, frame.w2c.astype(np.float32), W, H


def resize_image(img: Tensor, scale: float) -> Tensor:
    """Area-resizes an image to the size :func:`scaled_camera` gives. [H, W, C] -> [h, w, C]"""
    H, W = img.shape[:2]
    size = (max(1, round(H * scale)), max(1, round(W * scale)))
    return torch.nn.functional.interpolate(img.permute(2, 0, 1)[None], size=size, mode="area")[0].permute(1, 2, 0)


def build_components(cfg: dict[str, Any]) -> tuple[DatasetFormat, BodyModel, Deformer]:
    """Dataset, body model and deformer of a run config (plain dicts)."""
    data = build_dataset(cfg["data"])
    data.validate()
    body = BODY_MODELS.build(resolve_body_config(cfg["body_model"], data))
    deformer = DEFORMERS.build(cfg["deformer"], body=body)
    return data, body, deformer


def subject_shape(params: dict[str, np.ndarray], body: BodyModel) -> dict[str, np.ndarray]:
    """The subject's shape: those of one frame's body parameters that ``body`` declares as
    shape (``betas``; Anny's ``phenotype`` and ``local_changes`` too).

    Args:
        params: unbatched body parameters of one timestep.
        body: the body model they are for.
    """
    return {k: v for k, v in params.items() if k in body.shape_names()}


def training_shape(data: DatasetFormat, body: BodyModel) -> dict[str, Tensor]:
    """The subject's shape from the first training frame, batch 1: where the Gaussians are placed."""
    first = data.frames("train")[0].timestep
    return body_args(subject_shape(data.body_params(first), body), torch.float32)


def camera_extent(frames: list[Frame]) -> float:
    """3DGS's scene radius: 1.1 × the largest camera-centre distance from their mean.

    A single training camera (monocular data) has no spread: the radius is then 1, as
    GauHuman sets it for one view, so learning rates and size thresholds stay finite.
    """
    centres = np.stack([-f.w2c[:3, :3].T @ f.w2c[:3, 3] for f in frames])  # [C, 3]
    radius = float(1.1 * np.linalg.norm(centres - centres.mean(0), axis=1).max())
    return radius if radius > 1e-6 else 1.0
