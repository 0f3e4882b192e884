"""Small random scenes for the rasterizer tests, edge cases included."""

from __future__ import annotations

import math

import torch


def look_at(eye, target=(0.0, 0.0, 0.0), dtype=torch.float64) -> torch.Tensor:
    """World-to-camera matrix (OpenCV axes) of a camera at ``eye`` looking at ``target``. [4, 4]"""
    eye, target = torch.tensor(eye, dtype=dtype), torch.tensor(target, dtype=dtype)
    fwd = (target - eye) / (target - eye).norm()
    right = torch.linalg.cross(fwd, torch.tensor([0.0, -1.0, 0.0], dtype=dtype))
    right = right / right.norm()
    down = torch.linalg.cross(fwd, right)
    R = torch.stack([right, down, fwd])  # rows: camera x, y, z in world
    out = torch.eye(4, dtype=dtype)
    out[:3, :3], out[:3, 3] = R, -R @ eye
    return out


def cameras(n: int, width: int, height: int, dist: float = 3.0, dtype=torch.float64):
    """``n`` cameras on a circle around the origin: viewmats [n, 4, 4] and Ks [n, 3, 3]."""
    views, Ks = [], []
    for i in range(n):
        ang = 2 * math.pi * i / max(n, 1) * 0.25
        views.append(look_at((dist * math.sin(ang), 0.2 * i, -dist * math.cos(ang)), dtype=dtype))
        f = 0.9 * width
        Ks.append(torch.tensor([[f, 0, width / 2 + 0.3], [0, f * 1.05, height / 2 - 0.2], [0, 0, 1]], dtype=dtype))
    return torch.stack(views), torch.stack(Ks)


def random_scene(n=40, width=40, height=30, n_cams=2, seed=0, dtype=torch.float32, extent=0.8, scale=(0.02, 0.25)):
    """Keyword arguments for ``rasterize``: Gaussians in a cube of side 2·``extent``, seen from -z."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    lo, hi = scale
    viewmats, Ks = cameras(n_cams, width, height)
    scene = dict(
        means=(r(n, 3) * 2 - 1) * extent,
        quats=torch.randn(n, 4, generator=g, dtype=torch.float64),
        scales=lo * (hi / lo) ** r(n, 3),
        opacities=0.05 + 0.9 * r(n),
        colors=r(n, 3),
        viewmats=viewmats,
        Ks=Ks,
    )
    out = {k: v.to(dtype) for k, v in scene.items()}
    out.update(width=width, height=height)
    return out


def edge_case_scene(dtype=torch.float32):
    """Gaussians behind the camera, across the near plane, off-screen, degenerate and huge."""
    s = random_scene(n=36, seed=3, dtype=torch.float64)
    cam_z = s["viewmats"][0, 2, :3]  # camera 0's forward axis in world
    eye = -s["viewmats"][0, :3, :3].T @ s["viewmats"][0, :3, 3]
    means, scales = s["means"].clone(), s["scales"].clone()
    means[0:3] = eye - cam_z * torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)[:, None]  # behind camera 0
    means[3:6] = eye + cam_z * torch.tensor([0.005, 0.011, 0.02], dtype=torch.float64)[:, None]  # at the near plane
    scales[3:6] = 0.05
    means[6:9] = torch.tensor([[40.0, 0, 0], [0, -30, 0], [25, 25, 0]], dtype=torch.float64)  # off-screen
    scales[9] = 0.0  # a point
    scales[10, 0] = 0.0  # a flat disc
    scales[11, :2] = 1e-7  # a needle
    scales[12:14] = torch.tensor([2.0, 3.0], dtype=torch.float64)[:, None]  # covering every tile
    means[12:14] = torch.tensor([[0.1, 0.2, 0.3], [-0.2, 0.0, -0.5]], dtype=torch.float64)
    s.update(means=means, scales=scales)
    out = {k: (v.to(dtype) if torch.is_tensor(v) else v) for k, v in s.items()}
    return out


def empty_scene(dtype=torch.float32):
    """No Gaussians at all."""
    s = random_scene(n=0, seed=0, dtype=dtype)
    s["colors"] = torch.zeros(0, 3, dtype=dtype)
    return s
