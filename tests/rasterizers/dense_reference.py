"""Brute-force 3DGS renderer for the tests: every pixel against every Gaussian.

Written independently of the package: its own covariance, projection and SH code, no
tiles, no culling boxes; one global depth sort and the 3DGS loop per pixel, run in
float64. Only the compositing rules are shared: alpha = min(0.99, o·exp(-σ)), skip
alpha < 1/255 or σ < 0, stop before transmittance would drop below 1e-4.
"""

from __future__ import annotations

import torch
from torch import Tensor

SH_C = [
    [0.28209479177387814],
    [0.4886025119029199],
    [1.0925484305920792, 0.31539156525252005, 0.5462742152960396],
    [0.5900435899266435, 2.890611442640554, 0.4570457994644658, 0.3731763325901154, 1.445305721320277],
]


def rotation(q: Tensor) -> Tensor:
    """Rotation matrices of wxyz quaternions (normalised here). [N, 4] -> [N, 3, 3]"""
    w, x, y, z = (q / q.norm(dim=-1, keepdim=True)).unbind(-1)
    return torch.stack(
        [
            torch.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
        ],
        -2,
    )


def sh_rgb(deg: int, d: Tensor, coeffs: Tensor) -> Tensor:
    """3DGS SH colour, max(Σ Y_k c_k + 0.5, 0), for unit directions. [N, 3], [N, K, 3] -> [N, 3]"""
    x, y, z = d.unbind(-1)
    c0, c1, c2, c3 = SH_C
    basis = [torch.full_like(x, c0[0])]
    if deg >= 1:
        basis += [-c1[0] * y, c1[0] * z, -c1[0] * x]
    if deg >= 2:
        basis += [c2[0] * x * y, -c2[0] * y * z, c2[1] * (2 * z * z - x * x - y * y), -c2[0] * x * z,
                  c2[2] * (x * x - y * y)]  # fmt: skip
    if deg >= 3:
        basis += [
            -c3[0] * y * (3 * x * x - y * y), c3[1] * x * y * z, -c3[2] * y * (4 * z * z - x * x - y * y),
            c3[3] * z * (2 * z * z - 3 * x * x - 3 * y * y), -c3[2] * x * (4 * z * z - x * x - y * y),
            c3[4] * z * (x * x - y * y), -c3[0] * x * (x * x - 3 * y * y),
        ]  # fmt: skip
    rgb = sum(b[:, None] * coeffs[:, k] for k, b in enumerate(basis))
    return torch.clamp(rgb + 0.5, min=0.0)


def project_one(means, covars, viewmat, K, width, height, eps2d):
    """Screen-space centres, 2D covariances (filter added), raw determinants and depths."""
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    pc = means @ R.T + t
    x, y, z = pc.unbind(-1)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z_ = torch.where(z > 0, z, torch.ones_like(z))
    # The Jacobian is evaluated at the centre clamped to 1.3× the field of view.
    u = torch.clamp(x / z_, -(cx / fx) - 0.15 * width / fx, (width - cx) / fx + 0.15 * width / fx)
    v = torch.clamp(y / z_, -(cy / fy) - 0.15 * height / fy, (height - cy) / fy + 0.15 * height / fy)
    J = torch.zeros(len(z), 2, 3, dtype=means.dtype)
    J[:, 0, 0], J[:, 0, 2] = fx / z_, -fx * u / z_
    J[:, 1, 1], J[:, 1, 2] = fy / z_, -fy * v / z_
    cov = J @ R @ covars @ R.T @ J.transpose(1, 2)
    det_raw = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] * cov[:, 1, 0]
    cov = cov + eps2d * torch.eye(2, dtype=means.dtype)
    mean2d = torch.stack([fx * x / z_ + cx, fy * y / z_ + cy], -1)
    return mean2d, cov, det_raw, z


def render_dense(
    means, quats, scales, opacities, colors, viewmats, Ks, width, height,
    near_plane=0.01, far_plane=1e10, eps2d=0.3, sh_degree=None, backgrounds=None,
    render_mode="RGB", rasterize_mode="classic", covars=None,
):  # fmt: skip
    """Renders like ``rasterize`` (same arguments and outputs, meta omitted), slowly and in float64."""
    f64 = [None if t is None else t.double() for t in (means, quats, scales, opacities, colors, viewmats, Ks, backgrounds, covars)]
    means, quats, scales, opacities, colors, viewmats, Ks, backgrounds, covars = f64
    if covars is None:
        M = rotation(quats) @ torch.diag_embed(scales)
        covars = M @ M.transpose(1, 2)
    per_camera = colors is not None and colors.dim() == (3 if sh_degree is None else 4)
    out_c, out_a = [], []
    for c in range(viewmats.shape[0]):
        img, alpha = render_camera(
            means, covars, opacities, colors[c] if per_camera else colors, viewmats[c], Ks[c], width, height, near_plane, far_plane,
            eps2d, sh_degree, None if backgrounds is None else backgrounds[c], render_mode, rasterize_mode,
        )  # fmt: skip
        out_c.append(img)
        out_a.append(alpha)
    return torch.stack(out_c), torch.stack(out_a)


def render_camera(means, covars, opac, colors, viewmat, K, width, height, near, far, eps2d, sh_degree, bg,
                  render_mode, rasterize_mode):  # fmt: skip
    """One camera's image [H, W, D] and alpha [H, W, 1]."""
    mean2d, cov, det_raw, z = project_one(means, covars, viewmat, K, width, height, eps2d)
    det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] ** 2
    if rasterize_mode == "antialiased":
        opac = opac * torch.sqrt(torch.clamp(det_raw / torch.where(det > 0, det, torch.ones_like(det)), min=0))
    feats = None
    if render_mode not in ("D", "ED"):
        feats = colors
        if sh_degree is not None:
            campos = torch.linalg.inv(viewmat)[:3, 3]
            d = means - campos
            feats = sh_rgb(sh_degree, d / d.norm(dim=-1, keepdim=True), feats)
    if render_mode != "RGB":
        depth = z[:, None]
        feats = depth if feats is None else torch.cat([feats, depth], -1)
        if bg is not None:
            bg = torch.zeros(1, dtype=bg.dtype) if render_mode in ("D", "ED") else torch.cat([bg, bg.new_zeros(1)])
    keep = (z >= near) & (z <= far) & (z > 0) & (det > 0)
    idx = torch.nonzero(keep)[:, 0]
    idx = idx[torch.argsort(z[idx], stable=True)]
    ys, xs = torch.meshgrid(torch.arange(height, dtype=means.dtype) + 0.5, torch.arange(width, dtype=means.dtype) + 0.5,
                            indexing="ij")  # fmt: skip
    D = feats.shape[-1]
    T = torch.ones(height, width, dtype=means.dtype)
    done = torch.zeros(height, width, dtype=torch.bool)
    out = torch.zeros(height, width, D, dtype=means.dtype)
    for g in idx.tolist():
        inv = torch.linalg.inv(cov[g])
        dx, dy = xs - mean2d[g, 0], ys - mean2d[g, 1]
        sigma = 0.5 * (inv[0, 0] * dx * dx + inv[1, 1] * dy * dy) + inv[0, 1] * dx * dy
        alpha = torch.clamp(opac[g] * torch.exp(-sigma), max=0.99)
        use = ~done & (sigma >= 0) & (alpha >= 1.0 / 255.0)
        T_next = T * (1 - alpha)
        stop = use & (T_next < 1e-4)
        done = done | stop
        use = use & ~stop
        out = out + torch.where(use[..., None], (alpha * T)[..., None] * feats[g], torch.zeros_like(out))
        T = torch.where(use, T_next, T)
    if bg is not None:
        out = out + T[..., None] * bg
    if render_mode in ("ED", "RGB+ED"):
        out = torch.cat([out[..., :-1], out[..., -1:] / torch.clamp(1 - T[..., None], min=1e-10)], -1)
    return out, (1 - T)[..., None]

