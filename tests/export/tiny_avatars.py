"""Tiny trained avatars for the export and viewer tests, and an independent splat renderer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from avatarkit.engine.trainer import Trainer
from avatarkit.rasterizers import RASTERIZERS, RasterInputs, RasterSettings
from builders import FAST, compose_run

#: Both sides of every comparison render with the same backend (the CPU default), so a
#: result never depends on which backends a machine has.
BACKEND = "cpu"


def train_tiny(run_dir: Path, method: str = "gaussianavatars", steps: int = 4, extra: tuple[str, ...] = ()) -> Path:
    """Trains ``method`` for ``steps`` steps on the small procedural subject; returns the run folder."""
    cfg = compose_run([f"method={method}", *FAST, f"train.iterations={steps}", f"rasterizer={BACKEND}", *extra])
    Trainer(cfg, run_dir).fit()
    return run_dir


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(-10 * np.log10(max(float(((np.asarray(a, np.float64) - b) ** 2).mean()), 1e-20)))


def render_plain(means, quats, scales, opacities, colors, sh_degree, frame, background) -> np.ndarray:
    """Renders world-space Gaussians given as plain arrays through a dataset frame's camera. [H, W, 3]"""
    rasterizer = RASTERIZERS.build({"name": BACKEND})
    t = lambda a: torch.as_tensor(np.array(a), dtype=torch.float32)  # noqa: E731
    inputs = RasterInputs(
        means=t(means), quats=t(quats), scales=t(scales), opacities=t(opacities), colors=t(colors),
        viewmats=t(frame.w2c)[None], Ks=t(frame.K)[None], width=frame.width, height=frame.height,
        sh_degree=sh_degree, backgrounds=t(background)[None],
    )  # fmt: skip
    out = rasterizer(inputs, RasterSettings(near_plane=0.01, far_plane=100.0))
    return out.colors[0].numpy()
