"""An avatar: a body model, a deformer and the Gaussians it moves, rendered per frame."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from avatarkit.body_models import BODY_MODELS, resolve_body_config
from avatarkit.data.base import DATASETS, DatasetFormat, Frame
from avatarkit.deformers import DEFORMERS, Deformer
from avatarkit.errors import AvatarkitError
from avatarkit.gaussians import Gaussians, GaussianSet
from avatarkit.rasterizers.sh import sh_to_rgb


@dataclass
class Render:
    rgb: Tensor  # [H, W, 3]
    alpha: Tensor  # [H, W, 1]
    meta: dict[str, Any]


def body_args(params: dict[str, np.ndarray], dtype: torch.dtype) -> dict[str, Tensor]:
    """Unbatched per-timestep body parameters to batch-1 tensors."""
    return {k: torch.as_tensor(np.asarray(v), dtype=dtype).reshape(1, -1) for k, v in params.items()}


class Avatar(nn.Module):
    """Everything needed to render the subject in any pose from any camera.

    Args:
        body: the body model.
        deformer: attaches and poses the Gaussians.
        gaussians: the trainable Gaussian set.
        sh_degree: the largest SH degree the set stores.
    """

    def __init__(self, body: nn.Module, deformer: Deformer, gaussians: GaussianSet, sh_degree: int):
        super().__init__()
        self.body, self.deformer, self.gaussians = body, deformer, gaussians
        self.sh_degree = sh_degree

    def pose(self, params: dict[str, Tensor]) -> Gaussians:
        """World-space Gaussians for batch-1 body parameters."""
        return self.deform(self.body(**params))

    def deform(self, body_out: Any) -> Gaussians:
        """World-space Gaussians for a body model output (batch 1)."""
        return self.deformer(self.gaussians, body_out)

    def render(
        self,
        rasterizer,
        gs: Gaussians,
        frame: Frame,
        background: Tensor,
        sh_degree: int,
        render_cfg: dict[str, Any],
        image_scale: float = 1.0,
    ) -> Render:
        """Renders ``gs`` through the camera of ``frame``."""
        K, w2c, W, H = scaled_camera(frame, image_scale)
        colors = gs.colors
        if gs.sh_frames is not None:  # SH in per-Gaussian frames: colour computed here
            centre = torch.as_tensor(-w2c[:3, :3].T @ w2c[:3, 3]).to(gs.means)  # [3]
            local = torch.einsum("nij,ni->nj", gs.sh_frames, gs.means - centre)  # frameᵀ·d [N, 3]
            colors = sh_to_rgb(sh_degree, local, gs.sh)  # [N, 3]
        colors, alphas, meta = rasterizer(
            means=gs.means,
            quats=gs.quats,
            scales=gs.scales,
            opacities=gs.opacities,
            colors=gs.sh if colors is None else colors,
            covars=gs.covars,
            viewmats=torch.as_tensor(w2c)[None].to(gs.means),
            Ks=torch.as_tensor(K)[None].to(gs.means),
            width=W,
            height=H,
            sh_degree=sh_degree if colors is None else None,
            backgrounds=background[None].to(gs.means),
            **render_cfg,
        )
        return Render(colors[0], alphas[0], meta)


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


def build_components(cfg: dict[str, Any]) -> tuple[DatasetFormat, nn.Module, Deformer]:
    """Dataset, body model and deformer of a run config (plain dicts)."""
    data = DATASETS.build(cfg["data"])
    data.validate()
    body = BODY_MODELS.build(resolve_body_config(cfg["body_model"], data))
    deformer = DEFORMERS.build(cfg["deformer"], body=body)
    return data, body, deformer


def subject_shape(data: DatasetFormat) -> dict[str, Tensor]:
    """The subject's shape arguments (``betas``) from the first training frame, batch 1."""
    first = data.frames("train")[0].timestep
    return {k: v for k, v in body_args(data.body_params(first), torch.float32).items() if k == "betas"}


def camera_extent(frames: list[Frame]) -> float:
    """3DGS's scene radius: 1.1 × the largest camera-centre distance from their mean.

    A single training camera (monocular data) has no spread: the radius is then 1, as
    GauHuman sets it for one view, so learning rates and size thresholds stay finite.
    """
    centres = np.stack([-f.w2c[:3, :3].T @ f.w2c[:3, 3] for f in frames])  # [C, 3]
    radius = float(1.1 * np.linalg.norm(centres - centres.mean(0), axis=1).max())
    return radius if radius > 1e-6 else 1.0


@dataclass
class LoadedRun:
    cfg: dict[str, Any]
    data: DatasetFormat
    avatar: Avatar
    rasterizer: Any
    step: int
    checkpoint: dict[str, str] | None = None  # the file loaded and its SHA-256


def find_run(run: str, outputs: str = "outputs") -> Path:
    """A run folder by path, or ``last``: the newest run under ``outputs``."""
    if run == "last":
        found = [p for p in Path(outputs).glob("**/config.yaml") if ".hydra" not in p.parts]  # Hydra's own copy
        runs = sorted(found, key=lambda p: p.stat().st_mtime)
        if not runs:
            raise AvatarkitError(f"run=last: no run under {Path(outputs).resolve()} (no config.yaml found)")
        return runs[-1].parent
    path = Path(run)
    if not (path / "config.yaml").is_file():
        raise AvatarkitError(f"{path}: not a run folder (expected {path / 'config.yaml'})")
    return path


def load_run(run_dir: Path) -> LoadedRun:
    """Rebuilds a trained avatar from a run folder's config and newest checkpoint."""
    from avatarkit.avatar import checkpoint, run_config
    from avatarkit.rasterizers import RASTERIZERS

    cfg = run_config.read(run_dir)
    data, body, deformer = build_components(cfg)
    state = checkpoint.load(checkpoint.latest(run_dir))
    gaussians = GaussianSet(state["gaussians"]["params"], state["gaussians"]["attrs"])
    deformer.prepare(subject_shape(data))
    deformer.load_state_dict(state["deformer"])
    avatar = Avatar(body, deformer, gaussians, state["sh_degree"])
    return LoadedRun(cfg, data, avatar, RASTERIZERS.build(cfg["rasterizer"]), state["step"], state["loaded_from"])
