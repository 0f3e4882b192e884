"""The .splat encoder rounds colour, opacity and rotation to the nearest byte.

The records are decoded here from the layout's description (as antimatter15's viewer reads
them), independently of the encoder, and compared with the Gaussians that went in.
"""

from __future__ import annotations

import numpy as np
import torch

from avatarkit.export.splat import encode_splat
from avatarkit.gaussians import SH_C0, QuatScaleGaussians

N = 4000


def _gaussians(seed: int = 0) -> QuatScaleGaussians:
    g = torch.Generator().manual_seed(seed)
    quats = torch.randn(N, 4, generator=g, dtype=torch.float64)
    return QuatScaleGaussians(
        means=torch.randn(N, 3, generator=g, dtype=torch.float64),
        opacities=torch.rand(N, generator=g, dtype=torch.float64),
        quats=quats / quats.norm(dim=1, keepdim=True),
        scales=torch.rand(N, 3, generator=g, dtype=torch.float64) * 0.1 + 0.01,
        sh=(torch.rand(N, 1, 3, generator=g, dtype=torch.float64) - 0.5) / SH_C0,  # rgb uniform in 0..1
    )


def _decode(records: np.ndarray) -> dict[str, np.ndarray]:
    raw = records.view(np.uint8).reshape(-1, 32)
    floats = raw[:, :24].copy().view("<f4").reshape(-1, 6).astype(np.float64)
    q = (raw[:, 28:32].astype(np.float64) - 128) / 128
    return {"means": floats[:, :3], "rgba": raw[:, 24:28].astype(np.float64) / 255,
            "quats": q / np.linalg.norm(q, axis=1, keepdims=True)}  # fmt: skip


def test_colour_opacity_and_rotation_round_to_nearest():
    gs = _gaussians()
    decoded = _decode(encode_splat(gs, 0))
    # Records are reordered: match them to the inputs by position (float32 exact).
    order = np.lexsort(decoded["means"].T[::-1])
    inputs = np.lexsort(gs.means.float().double().numpy().T[::-1])
    rgba = np.concatenate([0.5 + SH_C0 * gs.sh[:, 0].numpy(), gs.opacities.numpy()[:, None]], 1)[inputs]
    err = decoded["rgba"][order] - rgba  # [N, 4]
    assert np.abs(err).max() <= 0.5 / 255 + 1e-6  # nearest; truncation reaches 1/255
    assert abs(err.mean()) < 0.05 / 255  # no bias; truncation gives -0.5/255
    q_in = gs.quats.numpy()[inputs]
    cos = np.abs((decoded["quats"][order] * q_in).sum(1)).clip(0, 1)
    angle = np.degrees(2 * np.arccos(cos))  # [N]
    truncated = (np.floor(q_in * 128 + 128).clip(0, 255) - 128) / 128
    truncated /= np.linalg.norm(truncated, axis=1, keepdims=True)
    angle_truncated = np.degrees(2 * np.arccos(np.abs((truncated * q_in).sum(1)).clip(0, 1)))
    # Rounding halves the step error: measured mean 0.42° (max 0.83°) here, 0.85° truncated.
    assert angle.mean() < 0.6 * angle_truncated.mean(), (angle.mean(), angle_truncated.mean())
    assert angle.max() < 1.0
