"""numba kernels of the ``cpu`` backend's projection: 3D Gaussians to screen ellipses and back.

The same rules as ``projection.py`` and ``sh.py`` (which stay the readable reference),
one (camera, Gaussian) pair at a time: camera transform, the EWA covariance ``T Σ Tᵀ``
with the Jacobian frozen outside 1.3× the field of view, the low-pass filter, conic,
opacity-aware screen box, Mip-Splatting compensation, spherical harmonics, and the
tile rectangle the binning needs. ``project_backward`` is its hand-written reverse
mode, to every Gaussian input and to the camera's world-to-camera matrix.

Arithmetic is float64 whatever the storage type: scalar code costs the same in either,
and float32 results are then the correctly rounded float64 ones. Workers take chunks
of Gaussians from a shared counter (``numba_runtime.jit.next_item``), so a worker that the
operating system parks does not hold the others up.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from avatarkit.rasterizers.cpu_kernels import (
    G_A, G_B, G_C, G_COLOR, G_MX, G_MY, G_O, G_RX, G_RY, JIT, f32_bits, next_item,
)  # fmt: skip
from avatarkit.rasterizers.projection import ALPHA_MIN, FOV_MARGIN, MAX_EXTENT

#: Gaussians per work item; per-item partial camera gradients keep sums deterministic.
CHUNK = 512
#: Largest box half extent in pixels (an infinite variance covers every tile).
MAX_RADIUS = 2.0**30

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (
    -0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
    -0.4570457994644658, 1.445305721320277, -0.5900435899266435,
)  # fmt: skip


# ---------------------------------------------------------------------------- pieces


@numba.njit(inline="always", **JIT)
def quat_rotation(w, x, y, z):
    """Rotation matrix entries (row-major) of a not necessarily unit wxyz quaternion."""
    r = 2.0 / max(w * w + x * x + y * y + z * z, 1e-24)
    return (
        1.0 - r * (y * y + z * z), r * (x * y - w * z), r * (x * z + w * y),
        r * (x * y + w * z), 1.0 - r * (x * x + z * z), r * (y * z - w * x),
        r * (x * z - w * y), r * (y * z + w * x), 1.0 - r * (x * x + y * y),
    )  # fmt: skip


@numba.njit(inline="always", **JIT)
def rotation_of(quats, n):
    """``quat_rotation`` of row ``n``, in float64."""
    w, x, y, z = np.float64(quats[n, 0]), np.float64(quats[n, 1]), np.float64(quats[n, 2]), np.float64(quats[n, 3])
    return quat_rotation(w, x, y, z)


@numba.njit(inline="always", **JIT)
def quat_rotation_vjp(w, x, y, z, g):
    """d L / d (w, x, y, z) from d L / d R (``g``, 9 entries row-major) for ``quat_rotation``."""
    s = w * w + x * x + y * y + z * z
    r = 2.0 / max(s, 1e-24)
    # R = I + r P with P quadratic in q; G = r dL/dR is dL/dP.
    p = (
        -(y * y + z * z), x * y - w * z, x * z + w * y,
        x * y + w * z, -(x * x + z * z), y * z - w * x,
        x * z - w * y, y * z + w * x, -(x * x + y * y),
    )  # fmt: skip
    g_r = 0.0
    for k in range(9):
        g_r += g[k] * p[k]
    G = (r * g[0], r * g[1], r * g[2], r * g[3], r * g[4], r * g[5], r * g[6], r * g[7], r * g[8])
    gw = -z * G[1] + y * G[2] + z * G[3] - x * G[5] - y * G[6] + x * G[7]
    gx = y * G[1] + z * G[2] + y * G[3] - 2.0 * x * G[4] - w * G[5] + z * G[6] + w * G[7] - 2.0 * x * G[8]
    gy = -2.0 * y * G[0] + x * G[1] + w * G[2] + x * G[3] + z * G[5] - w * G[6] + z * G[7] - 2.0 * y * G[8]
    gz = -2.0 * z * G[0] - w * G[1] + x * G[2] + w * G[3] - 2.0 * z * G[4] + y * G[5] + x * G[6] + y * G[7]
    if s > 1e-24:  # r = 2 / s: dr/ds = -r² / 2, ds/dq = 2q
        g_s2 = -g_r * r * r
        gw, gx, gy, gz = gw + g_s2 * w, gx + g_s2 * x, gy + g_s2 * y, gz + g_s2 * z
    return gw, gx, gy, gz


@numba.njit(inline="always", **JIT)
def sh_basis(degree, x, y, z, out):
    """The first (degree + 1)² real SH basis values at the unit direction (x, y, z), into ``out``."""
    out[0] = SH_C0
    if degree >= 1:
        out[1], out[2], out[3] = -SH_C1 * y, SH_C1 * z, -SH_C1 * x
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out[4] = SH_C2[0] * x * y
        out[5] = SH_C2[1] * y * z
        out[6] = SH_C2[2] * (2.0 * zz - xx - yy)
        out[7] = SH_C2[3] * x * z
        out[8] = SH_C2[4] * (xx - yy)
        if degree >= 3:
            out[9] = SH_C3[0] * y * (3.0 * xx - yy)
            out[10] = SH_C3[1] * x * y * z
            out[11] = SH_C3[2] * y * (4.0 * zz - xx - yy)
            out[12] = SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy)
            out[13] = SH_C3[4] * x * (4.0 * zz - xx - yy)
            out[14] = SH_C3[5] * z * (xx - yy)
            out[15] = SH_C3[6] * x * (xx - 3.0 * yy)


@numba.njit(inline="always", **JIT)
def sh_basis_vjp(degree, x, y, z, g):
    """d L / d (x, y, z) of the unit direction, from d L / d basis (``g``)."""
    gx, gy, gz = 0.0, 0.0, 0.0
    if degree >= 1:
        gx, gy, gz = -SH_C1 * g[3], -SH_C1 * g[1], SH_C1 * g[2]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        gx += SH_C2[0] * y * g[4] + SH_C2[3] * z * g[7] + 2.0 * SH_C2[4] * x * g[8] - 2.0 * SH_C2[2] * x * g[6]
        gy += SH_C2[0] * x * g[4] + SH_C2[1] * z * g[5] - 2.0 * SH_C2[2] * y * g[6] - 2.0 * SH_C2[4] * y * g[8]
        gz += SH_C2[1] * y * g[5] + 4.0 * SH_C2[2] * z * g[6] + SH_C2[3] * x * g[7]
        if degree >= 3:
            c = SH_C3
            gx += (6.0 * c[0] * x * y * g[9] + c[1] * y * z * g[10] - 2.0 * c[2] * x * y * g[11]
                   - 6.0 * c[3] * x * z * g[12] + c[4] * (4.0 * zz - 3.0 * xx - yy) * g[13]
                   + 2.0 * c[5] * x * z * g[14] + 3.0 * c[6] * (xx - yy) * g[15])  # fmt: skip
            gy += (3.0 * c[0] * (xx - yy) * g[9] + c[1] * x * z * g[10] + c[2] * (4.0 * zz - xx - 3.0 * yy) * g[11]
                   - 6.0 * c[3] * y * z * g[12] - 2.0 * c[4] * x * y * g[13] - 2.0 * c[5] * y * z * g[14]
                   - 6.0 * c[6] * x * y * g[15])  # fmt: skip
            gz += (c[1] * x * y * g[10] + 8.0 * c[2] * y * z * g[11] + c[3] * (6.0 * zz - 3.0 * xx - 3.0 * yy) * g[12]
                   + 8.0 * c[4] * x * z * g[13] + c[5] * (xx - yy) * g[14])  # fmt: skip
    return gx, gy, gz


@numba.njit(inline="always", **JIT)
def gaussian_shape(quats, scales, covars, use_covars, n):
    """Per Gaussian: M = R(q) S (so Σ = M Mᵀ), or Σ itself with ``use_covars``, and R(q); row-major, float64."""
    if use_covars:
        c = covars
        sigma = (np.float64(c[n, 0, 0]), np.float64(c[n, 0, 1]), np.float64(c[n, 0, 2]),
                 np.float64(c[n, 1, 0]), np.float64(c[n, 1, 1]), np.float64(c[n, 1, 2]),
                 np.float64(c[n, 2, 0]), np.float64(c[n, 2, 1]), np.float64(c[n, 2, 2]))  # fmt: skip
        return sigma, (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    R = rotation_of(quats, n)
    s0, s1, s2 = np.float64(scales[n, 0]), np.float64(scales[n, 1]), np.float64(scales[n, 2])
    M = (R[0] * s0, R[1] * s1, R[2] * s2, R[3] * s0, R[4] * s1, R[5] * s2, R[6] * s0, R[7] * s1, R[8] * s2)
    return M, R


@numba.njit(inline="always", **JIT)
def covariance_2d(t0, t1, shape, use_covars):
    """xx, xy, yy of the screen covariance T Σ Tᵀ for T with rows ``t0``, ``t1``.

    ``shape`` is Σ with ``use_covars``; otherwise M = R S, and T Σ Tᵀ = (T M)(T M)ᵀ.
    """
    a0, a1 = mat_t_vec(shape, t0), mat_t_vec(shape, t1)  # rows of T M, or of T Σ
    if use_covars:
        return dot3(a0, t0), dot3(a0, t1), dot3(a1, t1)
    return dot3(a0, a0), dot3(a0, a1), dot3(a1, a1)


@numba.njit(inline="always", **JIT)
def dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@numba.njit(inline="always", **JIT)
def mat_vec(S, v):
    """S v for a row-major 3×3 tuple."""
    return (S[0] * v[0] + S[1] * v[1] + S[2] * v[2], S[3] * v[0] + S[4] * v[1] + S[5] * v[2],
            S[6] * v[0] + S[7] * v[1] + S[8] * v[2])  # fmt: skip


@numba.njit(inline="always", **JIT)
def mat_t_vec(S, v):
    """Sᵀ v for a row-major 3×3 tuple."""
    return (S[0] * v[0] + S[3] * v[1] + S[6] * v[2], S[1] * v[0] + S[4] * v[1] + S[7] * v[2],
            S[2] * v[0] + S[5] * v[1] + S[8] * v[2])  # fmt: skip


@numba.njit(inline="always", **JIT)
def outer2(wa, a, b, wc, c, d):
    """wa · a bᵀ + wc · c dᵀ, row-major."""
    return (wa * a[0] * b[0] + wc * c[0] * d[0], wa * a[0] * b[1] + wc * c[0] * d[1], wa * a[0] * b[2] + wc * c[0] * d[2],
            wa * a[1] * b[0] + wc * c[1] * d[0], wa * a[1] * b[1] + wc * c[1] * d[1], wa * a[1] * b[2] + wc * c[1] * d[2],
            wa * a[2] * b[0] + wc * c[2] * d[0], wa * a[2] * b[1] + wc * c[2] * d[1],
            wa * a[2] * b[2] + wc * c[2] * d[2])  # fmt: skip


@numba.njit(inline="always", **JIT)
def covariance_2d_vjp(t0, t1, shape, use_covars, g_xx, g_xy, g_yy):
    """d L / d (t0, t1, shape) of ``covariance_2d``; tuples of 3, 3 and 9."""
    if use_covars:  # xx = t0ᵀ Σ t0, xy = t0ᵀ Σ t1, yy = t1ᵀ Σ t1
        S = shape
        s_t0, st_t0, s_t1, st_t1 = mat_vec(S, t0), mat_t_vec(S, t0), mat_vec(S, t1), mat_t_vec(S, t1)
        g_t0 = tuple_axpy(g_xx, (s_t0[0] + st_t0[0], s_t0[1] + st_t0[1], s_t0[2] + st_t0[2]), g_xy, s_t1)
        g_t1 = tuple_axpy(g_yy, (s_t1[0] + st_t1[0], s_t1[1] + st_t1[1], s_t1[2] + st_t1[2]), g_xy, st_t0)
        g_S = add9(outer2(g_xx, t0, t0, g_xy, t0, t1), outer2(g_yy, t1, t1, 0.0, t1, t1))
        return g_t0, g_t1, g_S
    a0, a1 = mat_t_vec(shape, t0), mat_t_vec(shape, t1)  # rows of A = T M
    ga0 = tuple_axpy(2.0 * g_xx, a0, g_xy, a1)
    ga1 = tuple_axpy(2.0 * g_yy, a1, g_xy, a0)
    return mat_vec(shape, ga0), mat_vec(shape, ga1), outer2(1.0, t0, ga0, 1.0, t1, ga1)


@numba.njit(inline="always", **JIT)
def tuple_axpy(wa, a, wb, b):
    """wa · a + wb · b for 3-tuples."""
    return (wa * a[0] + wb * b[0], wa * a[1] + wb * b[1], wa * a[2] + wb * b[2])


@numba.njit(inline="always", **JIT)
def camera_point(viewmats, c, px, py, pz):
    """(x, y, z) of a world point in camera ``c``."""
    x = viewmats[c, 0, 0] * px + viewmats[c, 0, 1] * py + viewmats[c, 0, 2] * pz + viewmats[c, 0, 3]
    y = viewmats[c, 1, 0] * px + viewmats[c, 1, 1] * py + viewmats[c, 1, 2] * pz + viewmats[c, 1, 3]
    z = viewmats[c, 2, 0] * px + viewmats[c, 2, 1] * py + viewmats[c, 2, 2] * pz + viewmats[c, 2, 3]
    return x, y, z


@numba.njit(inline="always", **JIT)
def clamp_bounds(Ks, c, width, height):
    """Bounds of x/z and y/z at which the EWA Jacobian freezes (1.3× the field of view)."""
    fx, fy, cx, cy = Ks[c, 0, 0], Ks[c, 1, 1], Ks[c, 0, 2], Ks[c, 1, 2]
    lim_x, lim_y = FOV_MARGIN * 0.5 * width / fx, FOV_MARGIN * 0.5 * height / fy
    return -cx / fx - lim_x, (width - cx) / fx + lim_x, -cy / fy - lim_y, (height - cy) / fy + lim_y


@numba.njit(inline="always", **JIT)
def view_rows(viewmats, Ks, c, x, y, rz, width, height):
    """Pixel centre, clamped normalised coordinates u, v and the rows of T = J R_cam."""
    fx, fy, cx, cy = Ks[c, 0, 0], Ks[c, 1, 1], Ks[c, 0, 2], Ks[c, 1, 2]
    u0, u1, v0, v1 = clamp_bounds(Ks, c, width, height)
    u = min(max(x * rz, u0), u1)
    v = min(max(y * rz, v0), v1)
    ja, jb, jc, jd = fx * rz, -fx * u * rz, fy * rz, -fy * v * rz
    V = viewmats
    t0 = (ja * V[c, 0, 0] + jb * V[c, 2, 0], ja * V[c, 0, 1] + jb * V[c, 2, 1], ja * V[c, 0, 2] + jb * V[c, 2, 2])
    t1 = (jc * V[c, 1, 0] + jd * V[c, 2, 0], jc * V[c, 1, 1] + jd * V[c, 2, 1], jc * V[c, 1, 2] + jd * V[c, 2, 2])
    return fx * x * rz + cx, fy * y * rz + cy, u, v, t0, t1


@numba.njit(inline="always", **JIT)
def conic_opacity(xx, xy, yy, eps2d, opacity, antialiased):
    """Filtered covariance, its conic and the (compensated) opacity.

    Returns:
        Conic (a, b, c), opacity, compensation, filtered variances and whether det > 0.
    """
    det_raw = xx * yy - xy * xy
    xxe, yye = xx + eps2d, yy + eps2d
    det = xxe * yye - xy * xy
    inv = 1.0 / det if det > 0.0 else 1.0
    comp = math.sqrt(max(det_raw * inv, 1e-20)) if antialiased else 1.0
    return yye * inv, -xy * inv, xxe * inv, opacity * comp, comp, xxe, yye, det > 0.0


@numba.njit(inline="always", **JIT)
def conic_opacity_vjp(xx, xy, yy, eps2d, opacity, antialiased, g_o, ga, gb, gc):
    """d L / d (opacity, xx, xy, yy) of ``conic_opacity`` for a pair with det > 0."""
    det_raw = xx * yy - xy * xy
    xxe, yye = xx + eps2d, yy + eps2d
    inv = 1.0 / (xxe * yye - xy * xy)
    g_opacity, g_inv, g_xx, g_xy, g_yy = g_o, 0.0, 0.0, 0.0, 0.0
    if antialiased:
        ratio = det_raw * inv
        comp = math.sqrt(max(ratio, 1e-20))
        g_opacity = g_o * comp
        if ratio >= 1e-20:
            g_ratio = g_o * opacity * 0.5 / comp
            g_inv += g_ratio * det_raw
            g_det_raw = g_ratio * inv
            g_xx += g_det_raw * yy
            g_yy += g_det_raw * xx
            g_xy -= 2.0 * g_det_raw * xy
    g_inv += ga * yye - gb * xy + gc * xxe
    g_det = -g_inv * inv * inv
    g_xx += gc * inv + g_det * yye
    g_yy += ga * inv + g_det * xxe
    g_xy -= gb * inv + 2.0 * g_det * xy
    return g_opacity, g_xx, g_xy, g_yy


@numba.njit(inline="always", **JIT)
def camera_vjp(viewmats, Ks, c, width, height, px, py, pz, x, y, rz, u, v, g_t0, g_t1, gmx, gmy, g_depth):
    """Reverse of camera point, pinhole and T = J R_cam.

    Returns:
        d L / d mean (3) and d L / d viewmats[c] rows 0..2 (12, row-major).
    """
    V = viewmats
    fx, fy = Ks[c, 0, 0], Ks[c, 1, 1]
    ja, jb, jc, jd = fx * rz, -fx * u * rz, fy * rz, -fy * v * rz
    g_ja = g_t0[0] * V[c, 0, 0] + g_t0[1] * V[c, 0, 1] + g_t0[2] * V[c, 0, 2]
    g_jb = g_t0[0] * V[c, 2, 0] + g_t0[1] * V[c, 2, 1] + g_t0[2] * V[c, 2, 2]
    g_jc = g_t1[0] * V[c, 1, 0] + g_t1[1] * V[c, 1, 1] + g_t1[2] * V[c, 1, 2]
    g_jd = g_t1[0] * V[c, 2, 0] + g_t1[1] * V[c, 2, 1] + g_t1[2] * V[c, 2, 2]
    g_rz = fx * g_ja - fx * u * g_jb + fy * g_jc - fy * v * g_jd + gmx * fx * x + gmy * fy * y
    g_x, g_y = gmx * fx * rz, gmy * fy * rz
    u0, u1, v0, v1 = clamp_bounds(Ks, c, width, height)
    if u0 <= x * rz <= u1:  # the clamp passes the gradient on
        g_u = -fx * rz * g_jb
        g_x += g_u * rz
        g_rz += g_u * x
    if v0 <= y * rz <= v1:
        g_v = -fy * rz * g_jd
        g_y += g_v * rz
        g_rz += g_v * y
    g_z = g_depth - g_rz * rz * rz
    gp = (V[c, 0, 0] * g_x + V[c, 1, 0] * g_y + V[c, 2, 0] * g_z,
          V[c, 0, 1] * g_x + V[c, 1, 1] * g_y + V[c, 2, 1] * g_z,
          V[c, 0, 2] * g_x + V[c, 1, 2] * g_y + V[c, 2, 2] * g_z)  # fmt: skip
    g_view = (
        g_x * px + ja * g_t0[0], g_x * py + ja * g_t0[1], g_x * pz + ja * g_t0[2], g_x,
        g_y * px + jc * g_t1[0], g_y * py + jc * g_t1[1], g_y * pz + jc * g_t1[2], g_y,
        g_z * px + jb * g_t0[0] + jd * g_t1[0], g_z * py + jb * g_t0[1] + jd * g_t1[1],
        g_z * pz + jb * g_t0[2] + jd * g_t1[2], g_z,
    )  # fmt: skip
    return gp, g_view


@numba.njit(inline="always", **JIT)
def screen_box(mx, my, var_x, var_y, opacity, valid, width, height):
    """Half extents (rx, ry) of the opacity-aware screen box, (0, 0) where culled."""
    extent = min(math.sqrt(2.0 * math.log(max(opacity, ALPHA_MIN) / ALPHA_MIN)), MAX_EXTENT)
    rx = min(math.ceil(extent * math.sqrt(max(var_x, 0.0))), MAX_RADIUS)
    ry = min(math.ceil(extent * math.sqrt(max(var_y, 0.0))), MAX_RADIUS)
    # Written so that NaN anywhere culls: every comparison with NaN is false.
    visible = valid and opacity >= ALPHA_MIN and (rx > 0.0 or ry > 0.0)
    visible = visible and mx + rx > 0.0 and mx - rx < width and my + ry > 0.0 and my - ry < height
    if not visible:
        return 0, 0
    return int(rx), int(ry)


@numba.njit(inline="always", **JIT)
def write_tiles(rects, keys, g, mx, my, rx, ry, z, tile_size, tile_width, tile_height):
    """Tile rectangle (gsplat's rule) and depth sort key of flattened Gaussian ``g``."""
    if rx <= 0 and ry <= 0:
        rects[g, 0], rects[g, 1], rects[g, 2], rects[g, 3] = 0, 0, 0, 0
        keys[g] = (np.int64(0x7FFFFFFF) << 32) | g  # after every real depth
        return
    ts = np.float64(tile_size)
    rects[g, 0] = min(max(math.floor((mx - rx) / ts), 0), tile_width)
    rects[g, 1] = min(max(math.floor((my - ry) / ts), 0), tile_height)
    rects[g, 2] = min(max(math.ceil((mx + rx) / ts), 0), tile_width)
    rects[g, 3] = min(max(math.ceil((my + ry) / ts), 0), tile_height)
    # Positive float32 depths sort like their bits; the index breaks ties, as torch's stable sort.
    keys[g] = (np.int64(f32_bits(np.float32(z))) << 32) | g


@numba.njit(inline="always", **JIT)
def view_direction(campos, c, px, py, pz):
    """Unit direction from camera ``c`` to a Gaussian, its length and 1 / max(length, 1e-12)."""
    dx, dy, dz = px - campos[c, 0], py - campos[c, 1], pz - campos[c, 2]
    norm = math.sqrt(dx * dx + dy * dy + dz * dz)
    inv_norm = 1.0 / max(norm, 1e-12)
    return dx * inv_norm, dy * inv_norm, dz * inv_norm, norm, inv_norm


@numba.njit(inline="always", **JIT)
def sh_colour(sh, sh_degree, basis, cc, n, d):
    """SH · coefficients + 0.5 of channel ``d`` (before the clamp at 0), ``basis`` filled already."""
    rgb = 0.5
    for b in range((sh_degree + 1) ** 2):
        rgb += basis[b] * sh[cc, n, b, d]
    return rgb


@numba.njit(**JIT)
def write_features(item, means, colors, sh, sh_degree, campos, depths, feats, pack, depth_channel, basis):
    """Features of the chunk's pairs into ``feats`` and the pack: colours as given, or
    max(SH · coefficients + 0.5, 0) along the view ray; camera depth last with ``depth_channel``.

    A pass of its own, so that the geometry loop carries no SH code when there is no SH.
    """
    C, N = depths.shape
    D = feats.shape[2]
    n_color = D - 1 if depth_channel else D
    per_camera = colors.shape[0] > 1 or sh.shape[0] > 1
    for n in range(item * CHUNK, min((item + 1) * CHUNK, N)):
        for c in range(C):
            cc = c if per_camera else 0
            if sh_degree >= 0 and n_color > 0:
                px, py, pz = np.float64(means[n, 0]), np.float64(means[n, 1]), np.float64(means[n, 2])
                ux, uy, uz, _, _ = view_direction(campos, c, px, py, pz)
                sh_basis(sh_degree, ux, uy, uz, basis)
                for d in range(3):
                    feats[c, n, d] = max(sh_colour(sh, sh_degree, basis, cc, n, d), 0.0)
            else:
                for d in range(n_color):
                    feats[c, n, d] = colors[cc, n, d]
            if depth_channel:
                feats[c, n, D - 1] = depths[c, n]
            for d in range(D):
                pack[c * N + n, G_COLOR + d] = feats[c, n, d]


@numba.njit(**JIT)
def features_vjp(item, means, sh, sh_degree, campos, radii, g_feats, g_means, g_colors, g_sh, g_campos, basis,
                 g_basis, depth_channel):  # fmt: skip
    """Reverse of ``write_features`` over the chunk's visible pairs.

    Adds to ``g_colors`` / ``g_sh`` and, through the SH view directions, sets ``g_means``
    of the chunk (the geometry pass adds its part after) and subtracts from ``g_campos``.
    """
    C, N = radii.shape[0], radii.shape[1]
    D = g_feats.shape[2]
    n_color = D - 1 if depth_channel else D
    per_camera = g_colors.shape[0] > 1 or g_sh.shape[0] > 1
    use_sh = sh_degree >= 0 and n_color > 0
    K = (sh_degree + 1) ** 2
    for n in range(item * CHUNK, min((item + 1) * CHUNK, N)):
        gx, gy, gz = 0.0, 0.0, 0.0
        for c in range(C):
            if radii[c, n, 0] <= 0 and radii[c, n, 1] <= 0:
                continue
            cc = c if per_camera else 0
            if not use_sh:
                for d in range(n_color):
                    g_colors[cc, n, d] += g_feats[c, n, d]
                continue
            px, py, pz = np.float64(means[n, 0]), np.float64(means[n, 1]), np.float64(means[n, 2])
            ux, uy, uz, norm, inv_norm = view_direction(campos, c, px, py, pz)
            sh_basis(sh_degree, ux, uy, uz, basis)
            g_basis[:K] = 0.0
            for d in range(3):
                if sh_colour(sh, sh_degree, basis, cc, n, d) >= 0.0:  # clamp_min passes the gradient at 0
                    g_rgb = np.float64(g_feats[c, n, d])
                    for b in range(K):
                        g_sh[cc, n, b, d] += basis[b] * g_rgb
                        g_basis[b] += sh[cc, n, b, d] * g_rgb
            gux, guy, guz = sh_basis_vjp(sh_degree, ux, uy, uz, g_basis)
            if norm >= 1e-12:  # d (d / |d|) = (I - u uᵀ) / |d|
                dot = ux * gux + uy * guy + uz * guz
                gdx, gdy, gdz = (gux - ux * dot) * inv_norm, (guy - uy * dot) * inv_norm, (guz - uz * dot) * inv_norm
            else:
                gdx, gdy, gdz = gux * inv_norm, guy * inv_norm, guz * inv_norm
            gx, gy, gz = gx + gdx, gy + gdy, gz + gdz
            g_campos[c, 0] -= gdx
            g_campos[c, 1] -= gdy
            g_campos[c, 2] -= gdz
        g_means[n, 0], g_means[n, 1], g_means[n, 2] = gx, gy, gz


@numba.njit(inline="always", **JIT)
def write_pack(pack, g, mx, my, a, b, c, o, rx, ry):
    """Geometry columns of row ``g`` of the pixel kernels' table (``write_features`` adds the features)."""
    pack[g, G_MX], pack[g, G_MY] = mx, my
    pack[g, G_A], pack[g, G_B], pack[g, G_C] = a, b, c
    pack[g, G_O], pack[g, G_RX], pack[g, G_RY] = o, rx, ry


# ---------------------------------------------------------------------------- forward


@numba.njit(**JIT)
def project_forward(counter, means, quats, scales, covars, use_covars, opacities, colors, sh, sh_degree, campos,
                    viewmats, Ks, width, height, near, far, eps2d, antialiased, depth_channel, tile_size, tile_width,
                    tile_height, means2d, depths, conics, opac, comps, radii, feats, rects, keys, pack):  # fmt: skip
    """One worker of the forward projection: claims chunks of Gaussians until none is left.

    Args:
        counter: shared work counter (``next_item``). [1] int64
        means: world centres. [N, 3]
        quats: wxyz rotations (unused with covars). [N, 4]
        scales: linear scales (unused with covars). [N, 3]
        covars: world covariances (used when ``use_covars``). [N, 3, 3]
        opacities: opacities in [0, 1]. [N]
        colors: precomputed features, per camera or shared (Cc = C or 1); used when ``sh_degree`` < 0. [Cc, N, Dc]
        sh: SH coefficients, per camera or shared; used when ``sh_degree`` ≥ 0. [Cc, N, K, 3]
        campos: camera centres (for SH view directions). [C, 3]
        viewmats: world-to-camera, float64. [C, 4, 4]
        Ks: intrinsics, float64. [C, 3, 3]
        depth_channel: append camera depth as the last feature.
        means2d, depths, conics, opac, comps, radii, feats: outputs, as ``projection.Projection``
            ([C, N, 2], [C, N], [C, N, 3], [C, N], [C, N], [C, N, 2] int32, [C, N, D]).
        rects: tile rectangle [x0, y0, x1, y1) per flattened Gaussian. [C*N, 4] int32
        keys: depth sort keys, (float32 depth bits) << 32 | index; culled ones sort last. [C*N] int64
        pack: the rows the pixel kernels read (``cpu_kernels.G_*`` columns). [C*N, K]
    """
    C, N = depths.shape
    n_items = (N + CHUNK - 1) // CHUNK
    basis = np.empty(16)
    while True:
        item = next_item(counter, n_items)
        if item < 0:
            break
        for n in range(item * CHUNK, min((item + 1) * CHUNK, N)):
            px, py, pz = np.float64(means[n, 0]), np.float64(means[n, 1]), np.float64(means[n, 2])
            shape, _ = gaussian_shape(quats, scales, covars, use_covars, n)
            for c in range(C):
                x, y, z = camera_point(viewmats, c, px, py, pz)
                in_depth = z >= near and z <= far and z > 0.0
                rz = 1.0 / z if in_depth else 1.0
                mx, my, _, _, t0, t1 = view_rows(viewmats, Ks, c, x, y, rz, width, height)
                xx, xy, yy = covariance_2d(t0, t1, shape, use_covars)
                a, b, cc, o, comp, xxe, yye, det_ok = conic_opacity(xx, xy, yy, eps2d, opacities[n], antialiased)
                means2d[c, n, 0], means2d[c, n, 1] = mx, my
                depths[c, n] = z
                conics[c, n, 0], conics[c, n, 1], conics[c, n, 2] = a, b, cc
                opac[c, n], comps[c, n] = o, comp
                # Box and tiles from the stored (maybe float32) centre, as the torch binning sees it.
                smx, smy = np.float64(means2d[c, n, 0]), np.float64(means2d[c, n, 1])
                rx, ry = screen_box(smx, smy, xxe, yye, o, in_depth and det_ok, width, height)
                radii[c, n, 0], radii[c, n, 1] = rx, ry
                write_tiles(rects, keys, c * N + n, smx, smy, rx, ry, z, tile_size, tile_width, tile_height)
                write_pack(pack, c * N + n, means2d[c, n, 0], means2d[c, n, 1], conics[c, n, 0], conics[c, n, 1],
                           conics[c, n, 2], opac[c, n], rx, ry)  # fmt: skip
        write_features(item, means, colors, sh, sh_degree, campos, depths, feats, pack, depth_channel, basis)


# ---------------------------------------------------------------------------- backward


@numba.njit(**JIT)
def project_backward(counter, means, quats, scales, covars, use_covars, opacities, colors, sh, sh_degree, campos,
                     viewmats, Ks, width, height, eps2d, antialiased, depth_channel, radii, g_means2d, g_depths,
                     g_conics, g_opac, g_feats, g_means, g_quats, g_scales, g_covars, g_opacities, g_colors, g_sh,
                     g_view_parts, g_campos_parts):  # fmt: skip
    """One worker of the reverse projection; chunks of Gaussians as in ``project_forward``.

    Culled pairs (``radii`` 0) get no gradient, as in gsplat. Gradients of shared
    inputs are summed over cameras; the cameras' own are summed per chunk into
    ``g_view_parts`` [n_chunks, C, 4, 4] and ``g_campos_parts`` [n_chunks, C, 3], which the
    caller adds up in chunk order (deterministic whatever the number of workers).
    ``g_colors`` / ``g_sh`` (zeroed by the caller) have the layout of ``colors`` / ``sh``;
    ``g_covars`` is written only with ``use_covars``, ``g_quats`` and ``g_scales`` only without.
    """
    C, N = g_depths.shape
    D = g_feats.shape[2]
    n_items = (N + CHUNK - 1) // CHUNK
    basis, g_basis = np.empty(16), np.empty(16)
    while True:
        item = next_item(counter, n_items)
        if item < 0:
            break
        g_view_parts[item] = 0.0
        g_campos_parts[item] = 0.0
        features_vjp(item, means, sh, sh_degree, campos, radii, g_feats, g_means, g_colors, g_sh, g_campos_parts[item],
                     basis, g_basis, depth_channel)  # fmt: skip
        for n in range(item * CHUNK, min((item + 1) * CHUNK, N)):
            px, py, pz = np.float64(means[n, 0]), np.float64(means[n, 1]), np.float64(means[n, 2])
            shape, R = gaussian_shape(quats, scales, covars, use_covars, n)
            o = np.float64(opacities[n])
            gp = (np.float64(g_means[n, 0]), np.float64(g_means[n, 1]), np.float64(g_means[n, 2]))  # the SH part
            g_shape = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            g_opacity = 0.0
            for c in range(C):
                if radii[c, n, 0] <= 0 and radii[c, n, 1] <= 0:
                    continue
                x, y, z = camera_point(viewmats, c, px, py, pz)
                rz = 1.0 / z
                _, _, u, v, t0, t1 = view_rows(viewmats, Ks, c, x, y, rz, width, height)
                xx, xy, yy = covariance_2d(t0, t1, shape, use_covars)
                ga, gb, gc = g_conics[c, n, 0], g_conics[c, n, 1], g_conics[c, n, 2]
                g_o, g_xx, g_xy, g_yy = conic_opacity_vjp(xx, xy, yy, eps2d, o, antialiased, g_opac[c, n], ga, gb, gc)
                g_t0, g_t1, d_shape = covariance_2d_vjp(t0, t1, shape, use_covars, g_xx, g_xy, g_yy)
                g_z = g_depths[c, n] + (g_feats[c, n, D - 1] if depth_channel else 0.0)
                d_p, d_view = camera_vjp(viewmats, Ks, c, width, height, px, py, pz, x, y, rz, u, v, g_t0, g_t1,
                                         g_means2d[c, n, 0], g_means2d[c, n, 1], g_z)  # fmt: skip
                gp = (gp[0] + d_p[0], gp[1] + d_p[1], gp[2] + d_p[2])
                g_shape = add9(g_shape, d_shape)
                g_opacity += g_o
                for i in range(3):
                    for j in range(4):
                        g_view_parts[item, c, i, j] += d_view[4 * i + j]
            g_means[n, 0], g_means[n, 1], g_means[n, 2] = gp
            g_opacities[n] = g_opacity
            write_shape_grads(quats, scales, g_quats, g_scales, g_covars, use_covars, n, R, g_shape)


@numba.njit(inline="always", **JIT)
def add9(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3], a[4] + b[4], a[5] + b[5], a[6] + b[6], a[7] + b[7],
            a[8] + b[8])  # fmt: skip


@numba.njit(inline="always", **JIT)
def write_shape_grads(quats, scales, g_quats, g_scales, g_covars, use_covars, n, R, g_shape):
    """d L / d Σ as it is, or d L / d M = R S on to the scales and, through R, the quaternion."""
    if use_covars:
        for j in range(3):
            for k in range(3):
                g_covars[n, j, k] = g_shape[3 * j + k]
        return
    s = (np.float64(scales[n, 0]), np.float64(scales[n, 1]), np.float64(scales[n, 2]))
    for k in range(3):
        g_scales[n, k] = g_shape[k] * R[k] + g_shape[3 + k] * R[3 + k] + g_shape[6 + k] * R[6 + k]
    g_R = (g_shape[0] * s[0], g_shape[1] * s[1], g_shape[2] * s[2], g_shape[3] * s[0], g_shape[4] * s[1],
           g_shape[5] * s[2], g_shape[6] * s[0], g_shape[7] * s[1], g_shape[8] * s[2])  # fmt: skip
    w, x, y, z = np.float64(quats[n, 0]), np.float64(quats[n, 1]), np.float64(quats[n, 2]), np.float64(quats[n, 3])
    g_quats[n, 0], g_quats[n, 1], g_quats[n, 2], g_quats[n, 3] = quat_rotation_vjp(w, x, y, z, g_R)
