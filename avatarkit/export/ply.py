"""The INRIA 3DGS PLY layout: what SuperSplat, antimatter15 and gsplat viewers read."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement

from avatarkit.gaussians import Gaussians, inverse_sigmoid


def property_names(sh_degree: int) -> list[str]:
    """Vertex properties in the reference order for SH degree ``sh_degree``."""
    rest = 3 * ((sh_degree + 1) ** 2 - 1)
    return [
        "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2",
        *[f"f_rest_{i}" for i in range(rest)],
        "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
    ]  # fmt: skip


def write_ply(path: Path, gs: Gaussians, sh_degree: int) -> int:
    """Writes world-space Gaussians; returns how many were written.

    Opacity is stored as a logit, scale as a log, rotation as a wxyz quaternion, and the
    SH rest coefficients channel-major (every R coefficient, then G, then B).
    """
    if gs.sh is None or gs.quats is None or gs.scales is None:
        raise ValueError("PLY export needs SH colours and quaternion + scale shapes")
    k = (sh_degree + 1) ** 2
    sh = gs.sh[:, :k].detach().cpu().double()  # [N, k, 3]
    n = sh.shape[0]
    opac = gs.opacities.detach().cpu().double().clamp(1e-6, 1 - 1e-6)
    cols = [
        gs.means.detach().cpu().double(),
        torch.zeros(n, 3, dtype=torch.float64),
        sh[:, 0],
        sh[:, 1:].transpose(1, 2).reshape(n, -1),  # [N, 3·(k-1)] channel-major
        inverse_sigmoid(opac)[:, None],
        gs.scales.detach().cpu().double().clamp_min(1e-12).log(),
        torch.nn.functional.normalize(gs.quats.detach().cpu().double(), dim=-1),
    ]
    values = torch.cat(cols, dim=1).numpy().astype(np.float32)  # [N, P]
    names = property_names(sh_degree)
    vertex = np.empty(n, dtype=[(name, "<f4") for name in names])
    for i, name in enumerate(names):
        vertex[name] = values[:, i]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<").write(str(tmp))
    tmp.replace(path)
    return n
