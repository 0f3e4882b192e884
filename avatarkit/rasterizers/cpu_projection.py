"""numba kernels of the ``cpu`` backend's projection: 3D Gaussians to screen ellipses and back.

The same rules as ``projection.py`` and ``sh.py`` (which stay the readable reference),
one (camera, Gaussian) pair at a time: camera transform, the EWA covariance ``T Σ Tᵀ``
with the Jacobian frozen outside 1.3× the field of view, the low-pass filter, conic,
opacity-aware screen box, Mip-Splatting compensation, spherical harmonics, and the
tile rectangle the binning needs. ``project_backward`` is its hand-written reverse
mode, to every Gaussian input and to the camera's world-to-camera matrix.

Arithmetic is float64 whatever the storage type: scalar code costs the same in either,
and float32 results are then the correctly rounded float64 ones. Workers take chunks
of Gaussians from a shared counter (``cpu_kernels.next_item``), so a worker that the
operating system parks does not hold the others up.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from avatarkit.rasterizers.cpu_kernels import JIT, f32_bits, next_item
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
def camera_point(viewmats, c, px, py, pz):
    """(x, y, z) of a world point in camera ``c``."""
    x = viewmats[c, 0, 0] * px + viewmats[c, 0, 1] * py + viewmats[c, 0, 2] * pz + viewmats[c, 0, 3]
    y = viewmats[c, 1, 0] * px + viewmats[c, 1, 1] * py + viewmats[c, 1, 2] * pz + viewmats[c, 1, 3]
    z = viewmats[c, 2, 0] * px + viewmats[c, 2, 1] * py + viewmats[c, 2, 2] * pz + viewmats[c, 2, 3]
    return x, y, z


@numba.njit(inline="always", **JIT)
def view_rows(viewmats, c, x, y, rz, Ks, width, height):
    """Pixel centre, clamped normalised coordinates and the two rows of T = J R (6 numbers)."""
    fx, fy, cx, cy = Ks[c, 0, 0], Ks[c, 1, 1], Ks[c, 0, 2], Ks[c, 1, 2]
    lim_x, lim_y = FOV_MARGIN * 0.5 * width / fx, FOV_MARGIN * 0.5 * height / fy
    u = min(max(x * rz, -cx / fx - lim_x), (width - cx) / fx + lim_x)
    v = min(max(y * rz, -cy / fy - lim_y), (height - cy) / fy + lim_y)
    ja, jb, jc, jd = fx * rz, -fx * u * rz, fy * rz, -fy * v * rz
    t0 = (ja * viewmats[c, 0, 0] + jb * viewmats[c, 2, 0], ja * viewmats[c, 0, 1] + jb * viewmats[c, 2, 1],
          ja * viewmats[c, 0, 2] + jb * viewmats[c, 2, 2])  # fmt: skip
    t1 = (jc * viewmats[c, 1, 0] + jd * viewmats[c, 2, 0], jc * viewmats[c, 1, 1] + jd * viewmats[c, 2, 1],
          jc * viewmats[c, 1, 2] + jd * viewmats[c, 2, 2])  # fmt: skip
    return fx * x * rz + cx, fy * y * rz + cy, u, v, t0, t1


@numba.njit(inline="always", **JIT)
def covariance_2d(n, t0, t1, quats, scales, covars, use_covars):
    """xx, xy, yy of T Σ Tᵀ, Σ given as ``covars[n]`` or as R(q) S² R(q)ᵀ."""
    if use_covars:
        xx, xy, yy = 0.0, 0.0, 0.0
        for k in range(3):  # column k of T Σ
            s0 = t0[0] * covars[n, 0, k] + t0[1] * covars[n, 1, k] + t0[2] * covars[n, 2, k]
            s1 = t1[0] * covars[n, 0, k] + t1[1] * covars[n, 1, k] + t1[2] * covars[n, 2, k]
            xx += s0 * t0[k]
            xy += s0 * t1[k]
            yy += s1 * t1[k]
        return xx, xy, yy
    R = rotation_of(quats, n)
    xx, xy, yy = 0.0, 0.0, 0.0
    for k in range(3):  # column k of A = T R S
        sk = np.float64(scales[n, k])
        a0 = (t0[0] * R[k] + t0[1] * R[3 + k] + t0[2] * R[6 + k]) * sk
        a1 = (t1[0] * R[k] + t1[1] * R[3 + k] + t1[2] * R[6 + k]) * sk
        xx += a0 * a0
        xy += a0 * a1
        yy += a1 * a1
    return xx, xy, yy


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


# ---------------------------------------------------------------------------- forward


@numba.njit(**JIT)
def project_forward(counter, means, quats, scales, covars, use_covars, opacities, colors, sh, sh_degree, campos,
                    viewmats, Ks, width, height, near, far, eps2d, antialiased, depth_channel, tile_size, tile_width,
                    tile_height, means2d, depths, conics, opac, comps, radii, feats, rects, keys, pack,
                    pack_cols):  # fmt: skip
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
        pack: the pixel kernels' rows (``cpu_kernels.G_*`` columns). [C*N, K]
        pack_cols: fill ``pack`` (False when only the projection is wanted).
    """
    C, N = depths.shape
    n_chunks = (N + CHUNK - 1) // CHUNK
    basis = np.empty(16)
    while True:
        k = next_item(counter, n_chunks)
        if k < 0:
            break
        for n in range(k * CHUNK, min((k + 1) * CHUNK, N)):
            for c in range(C):
                project_one(c, n, means, quats, scales, covars, use_covars, opacities, colors, sh, sh_degree,
                            campos, viewmats, Ks, width, height, near, far, eps2d, antialiased, depth_channel,
                            tile_size, tile_width, tile_height, means2d, depths, conics, opac, comps, radii, feats,
                            rects, keys, pack, pack_cols, basis)  # fmt: skip


@numba.njit(**JIT)
def project_one(c, n, means, quats, scales, covars, use_covars, opacities, colors, sh, sh_degree, campos, viewmats,
                Ks, width, height, near, far, eps2d, antialiased, depth_channel, tile_size, tile_width, tile_height,
                means2d, depths, conics, opac, comps, radii, feats, rects, keys, pack, pack_cols, basis):  # fmt: skip
    """Forward projection of Gaussian ``n`` into camera ``c`` (see ``project_forward``)."""
    N = depths.shape[1]
    px, py, pz = np.float64(means[n, 0]), np.float64(means[n, 1]), np.float64(means[n, 2])
    x, y, z = camera_point(viewmats, c, px, py, pz)
    in_depth = z >= near and z <= far and z > 0.0
    rz = 1.0 / z if in_depth else 1.0
    mx, my, _, _, t0, t1 = view_rows(viewmats, c, x, y, rz, Ks, width, height)
    xx, xy, yy = covariance_2d(n, t0, t1, quats, scales, covars, use_covars)
    det_raw = xx * yy - xy * xy
    xxe, yye = xx + eps2d, yy + eps2d
    det = xxe * yye - xy * xy
    inv = 1.0 / det if det > 0.0 else 1.0
    o = np.float64(opacities[n])
    comp = math.sqrt(max(det_raw * inv, 1e-20)) if antialiased else 1.0
    o *= comp
    means2d[c, n, 0], means2d[c, n, 1] = mx, my
    depths[c, n] = z
    conics[c, n, 0], conics[c, n, 1], conics[c, n, 2] = yye * inv, -xy * inv, xxe * inv
    opac[c, n] = o
    comps[c, n] = comp
    # The box and tiles come from the stored (possibly float32) centre, as the torch binning sees it.
    smx, smy = np.float64(means2d[c, n, 0]), np.float64(means2d[c, n, 1])
    rx, ry = screen_box(smx, smy, xxe, yye, o, in_depth and det > 0.0, width, height)
    radii[c, n, 0], radii[c, n, 1] = rx, ry
    g = c * N + n
    if rx > 0 or ry > 0:
        ts = np.float64(tile_size)
        rects[g, 0] = min(max(math.floor((smx - rx) / ts), 0), tile_width)
        rects[g, 1] = min(max(math.floor((smy - ry) / ts), 0), tile_height)
        rects[g, 2] = min(max(math.ceil((smx + rx) / ts), 0), tile_width)
        rects[g, 3] = min(max(math.ceil((smy + ry) / ts), 0), tile_height)
        bits = np.int64(f32_bits(np.float32(z)))
        keys[g] = (bits << 32) | g
    else:
        rects[g, 0], rects[g, 1], rects[g, 2], rects[g, 3] = 0, 0, 0, 0
        keys[g] = (np.int64(0x7FFFFFFF) << 32) | g
    D = feats.shape[2]
    n_color = D - 1 if depth_channel else D
    cc = c if colors.shape[0] > 1 or sh.shape[0] > 1 else 0
    if sh_degree >= 0 and n_color > 0:
        dx, dy, dz = px - campos[c, 0], py - campos[c, 1], pz - campos[c, 2]
        inv_norm = 1.0 / max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
        sh_basis(sh_degree, dx * inv_norm, dy * inv_norm, dz * inv_norm, basis)
        for d in range(3):
            rgb = 0.5
            for b in range((sh_degree + 1) ** 2):
                rgb += basis[b] * sh[cc, n, b, d]
            feats[c, n, d] = max(rgb, 0.0)
    else:
        for d in range(n_color):
            feats[c, n, d] = colors[cc, n, d]
    if depth_channel:
        feats[c, n, D - 1] = z
    if pack_cols:
        pack[g, 0], pack[g, 1] = means2d[c, n, 0], means2d[c, n, 1]
        pack[g, 2], pack[g, 3], pack[g, 4] = conics[c, n, 0], conics[c, n, 1], conics[c, n, 2]
        pack[g, 5], pack[g, 6] = opac[c, n], ry
        for d in range(D):
            pack[g, 8 + d] = feats[c, n, d]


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
    ``g_colors`` / ``g_sh`` have the layout of ``colors`` / ``sh``; ``g_covars`` is
    written only with ``use_covars``, ``g_quats`` and ``g_scales`` only without.
    """
    C, N = g_depths.shape
    n_chunks = (N + CHUNK - 1) // CHUNK
    basis = np.empty(16)
    g_basis = np.empty(16)
    scratch = np.empty(24)
    while True:
        k = next_item(counter, n_chunks)
        if k < 0:
            break
        g_view_parts[k] = 0.0
        g_campos_parts[k] = 0.0
        for n in range(k * CHUNK, min((k + 1) * CHUNK, N)):
            backward_one(n, means, quats, scales, covars, use_covars, opacities, colors, sh, sh_degree, campos,
                         viewmats, Ks, width, height, eps2d, antialiased, depth_channel, radii, g_means2d, g_depths,
                         g_conics, g_opac, g_feats, g_means, g_quats, g_scales, g_covars, g_opacities, g_colors, g_sh,
                         g_view_parts[k], g_campos_parts[k], basis, g_basis, scratch)  # fmt: skip


@numba.njit(**JIT)
def backward_one(n, means, quats, scales, covars, use_covars, opacities, colors, sh, sh_degree, campos, viewmats, Ks,
                 width, height, eps2d, antialiased, depth_channel, radii, g_means2d, g_depths, g_conics, g_opac,
                 g_feats, g_means, g_quats, g_scales, g_covars, g_opacities, g_colors, g_sh, g_view, g_campos, basis,
                 g_basis, scratch):  # fmt: skip
    """All cameras' gradient contributions of Gaussian ``n`` (see ``project_backward``)."""
    C = g_depths.shape[0]
    D = g_feats.shape[2]
    n_color = D - 1 if depth_channel else D
    shared = colors.shape[0] == 1 and sh.shape[0] == 1
    px, py, pz = np.float64(means[n, 0]), np.float64(means[n, 1]), np.float64(means[n, 2])
    # Scratch: d L / d R(q) or d L / d Σ [0:9], d L / d scales [9:12], d L / d mean [12:15],
    # d L / d T rows [16:19] and [19:22].
    scratch[:] = 0.0
    g_R, g_s, gp, g_t0, g_t1 = scratch[0:9], scratch[9:12], scratch[12:15], scratch[16:19], scratch[19:22]
    g_o_total = 0.0
    R = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0) if use_covars else rotation_of(quats, n)
    for c in range(C):
        if radii[c, n, 0] <= 0 and radii[c, n, 1] <= 0:
            continue
        cc = 0 if shared else c
        x, y, z = camera_point(viewmats, c, px, py, pz)
        rz = 1.0 / z
        mx, my, u, v, t0, t1 = view_rows(viewmats, c, x, y, rz, Ks, width, height)
        fx, fy = Ks[c, 0, 0], Ks[c, 1, 1]
        # ---- recompute the 2D covariance, keeping A = T R S for the quaternion path
        if use_covars:
            xx, xy, yy = covariance_2d(n, t0, t1, quats, scales, covars, use_covars)
            a0 = (0.0, 0.0, 0.0)
            a1 = (0.0, 0.0, 0.0)
        else:
            a0 = ((t0[0] * R[0] + t0[1] * R[3] + t0[2] * R[6]) * scales[n, 0],
                  (t0[0] * R[1] + t0[1] * R[4] + t0[2] * R[7]) * scales[n, 1],
                  (t0[0] * R[2] + t0[1] * R[5] + t0[2] * R[8]) * scales[n, 2])  # fmt: skip
            a1 = ((t1[0] * R[0] + t1[1] * R[3] + t1[2] * R[6]) * scales[n, 0],
                  (t1[0] * R[1] + t1[1] * R[4] + t1[2] * R[7]) * scales[n, 1],
                  (t1[0] * R[2] + t1[1] * R[5] + t1[2] * R[8]) * scales[n, 2])  # fmt: skip
            xx = a0[0] * a0[0] + a0[1] * a0[1] + a0[2] * a0[2]
            xy = a0[0] * a1[0] + a0[1] * a1[1] + a0[2] * a1[2]
            yy = a1[0] * a1[0] + a1[1] * a1[1] + a1[2] * a1[2]
        det_raw = xx * yy - xy * xy
        xxe, yye = xx + eps2d, yy + eps2d
        inv = 1.0 / (xxe * yye - xy * xy)  # > 0: the pair is not culled
        o = np.float64(opacities[n])
        # ---- opacity and compensation
        g_inv, g_xxe, g_yye, g_xy, g_xx, g_yy = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        g_oe = np.float64(g_opac[c, n])
        if antialiased:
            ratio = det_raw * inv
            comp = math.sqrt(max(ratio, 1e-20))
            g_o_total += g_oe * comp
            if ratio >= 1e-20:
                g_ratio = g_oe * o * 0.5 / comp
                g_inv += g_ratio * det_raw
                g_det_raw = g_ratio * inv
                g_xx += g_det_raw * yy
                g_yy += g_det_raw * xx
                g_xy -= 2.0 * g_det_raw * xy
        else:
            g_o_total += g_oe
        # ---- conic (yye, -xy, xxe) / det
        ga, gb, gc = np.float64(g_conics[c, n, 0]), np.float64(g_conics[c, n, 1]), np.float64(g_conics[c, n, 2])
        g_inv += ga * yye - gb * xy + gc * xxe
        g_yye += ga * inv
        g_xy -= gb * inv
        g_xxe += gc * inv
        g_det = -g_inv * inv * inv
        g_xxe += g_det * yye
        g_yye += g_det * xxe
        g_xy -= 2.0 * g_det * xy
        g_xx += g_xxe
        g_yy += g_yye
        # ---- 2D covariance to T (and to R(q), S or Σ)
        g_t0[:] = 0.0
        g_t1[:] = 0.0
        if use_covars:
            for j in range(3):
                for k in range(3):
                    sjk = covars[n, j, k]
                    g_R[3 * j + k] += g_xx * t0[j] * t0[k] + g_xy * t0[j] * t1[k] + g_yy * t1[j] * t1[k]
                    g_t0[j] += g_xx * sjk * t0[k] + g_xy * sjk * t1[k]
                    g_t0[k] += g_xx * sjk * t0[j]
                    g_t1[k] += g_xy * sjk * t0[j] + g_yy * sjk * t1[j]
                    g_t1[j] += g_yy * sjk * t1[k]
        else:
            for k in range(3):
                ga0 = 2.0 * g_xx * a0[k] + g_xy * a1[k]
                ga1 = 2.0 * g_yy * a1[k] + g_xy * a0[k]
                sk = np.float64(scales[n, k])
                g_s[k] += ga0 * (t0[0] * R[k] + t0[1] * R[3 + k] + t0[2] * R[6 + k])
                g_s[k] += ga1 * (t1[0] * R[k] + t1[1] * R[3 + k] + t1[2] * R[6 + k])
                for j in range(3):
                    g_R[3 * j + k] += sk * (ga0 * t0[j] + ga1 * t1[j])
                    g_t0[j] += R[3 * j + k] * sk * ga0
                    g_t1[j] += R[3 * j + k] * sk * ga1
        # ---- T = J R_cam, J from (u, v) and 1/z
        ja, jb, jc, jd = fx * rz, -fx * u * rz, fy * rz, -fy * v * rz
        g_ja = g_t0[0] * viewmats[c, 0, 0] + g_t0[1] * viewmats[c, 0, 1] + g_t0[2] * viewmats[c, 0, 2]
        g_jb = g_t0[0] * viewmats[c, 2, 0] + g_t0[1] * viewmats[c, 2, 1] + g_t0[2] * viewmats[c, 2, 2]
        g_jc = g_t1[0] * viewmats[c, 1, 0] + g_t1[1] * viewmats[c, 1, 1] + g_t1[2] * viewmats[c, 1, 2]
        g_jd = g_t1[0] * viewmats[c, 2, 0] + g_t1[1] * viewmats[c, 2, 1] + g_t1[2] * viewmats[c, 2, 2]
        for j in range(3):
            g_view[c, 0, j] += ja * g_t0[j]
            g_view[c, 1, j] += jc * g_t1[j]
            g_view[c, 2, j] += jb * g_t0[j] + jd * g_t1[j]
        g_rz = fx * g_ja - fx * u * g_jb + fy * g_jc - fy * v * g_jd
        g_u, g_v = -fx * rz * g_jb, -fy * rz * g_jd
        gmx, gmy = np.float64(g_means2d[c, n, 0]), np.float64(g_means2d[c, n, 1])
        g_x, g_y = gmx * fx * rz, gmy * fy * rz
        g_rz += gmx * fx * x + gmy * fy * y
        cx, cy = Ks[c, 0, 2], Ks[c, 1, 2]
        lim_x, lim_y = FOV_MARGIN * 0.5 * width / fx, FOV_MARGIN * 0.5 * height / fy
        if -cx / fx - lim_x <= x * rz <= (width - cx) / fx + lim_x:  # clamp passes the gradient
            g_x += g_u * rz
            g_rz += g_u * x
        if -cy / fy - lim_y <= y * rz <= (height - cy) / fy + lim_y:
            g_y += g_v * rz
            g_rz += g_v * y
        g_z = g_depths[c, n] - g_rz * rz * rz
        if depth_channel:
            g_z += g_feats[c, n, D - 1]
        # ---- colours: copied, or SH along the view ray
        if sh_degree >= 0 and n_color > 0:
            dx, dy, dz = px - campos[c, 0], py - campos[c, 1], pz - campos[c, 2]
            norm = math.sqrt(dx * dx + dy * dy + dz * dz)
            inv_norm = 1.0 / max(norm, 1e-12)
            ux, uy, uz = dx * inv_norm, dy * inv_norm, dz * inv_norm
            sh_basis(sh_degree, ux, uy, uz, basis)
            K = (sh_degree + 1) ** 2
            g_basis[:K] = 0.0
            for d in range(3):
                rgb = 0.5
                for b in range(K):
                    rgb += basis[b] * sh[cc, n, b, d]
                if rgb >= 0.0:
                    g_rgb = np.float64(g_feats[c, n, d])
                    for b in range(K):
                        g_sh[cc, n, b, d] += basis[b] * g_rgb
                        g_basis[b] += sh[cc, n, b, d] * g_rgb
            gux, guy, guz = sh_basis_vjp(sh_degree, ux, uy, uz, g_basis)
            if norm >= 1e-12:
                dot = ux * gux + uy * guy + uz * guz
                gdx, gdy, gdz = (gux - ux * dot) * inv_norm, (guy - uy * dot) * inv_norm, (guz - uz * dot) * inv_norm
            else:
                gdx, gdy, gdz = gux * inv_norm, guy * inv_norm, guz * inv_norm
            gp[0] += gdx
            gp[1] += gdy
            gp[2] += gdz
            g_campos[c, 0] -= gdx
            g_campos[c, 1] -= gdy
            g_campos[c, 2] -= gdz
        else:
            for d in range(n_color):
                g_colors[cc, n, d] += g_feats[c, n, d]
        # ---- camera point (x, y, z) = R_cam p + t
        gq = (g_x, g_y, g_z)
        for i in range(3):
            gp[0] += viewmats[c, i, 0] * gq[i]
            gp[1] += viewmats[c, i, 1] * gq[i]
            gp[2] += viewmats[c, i, 2] * gq[i]
            g_view[c, i, 0] += gq[i] * px
            g_view[c, i, 1] += gq[i] * py
            g_view[c, i, 2] += gq[i] * pz
            g_view[c, i, 3] += gq[i]
    g_means[n, 0], g_means[n, 1], g_means[n, 2] = gp[0], gp[1], gp[2]
    g_opacities[n] = g_o_total
    if use_covars:
        for j in range(3):
            for k in range(3):
                g_covars[n, j, k] = g_R[3 * j + k]
    else:
        g_scales[n, 0], g_scales[n, 1], g_scales[n, 2] = g_s[0], g_s[1], g_s[2]
        gw, gx, gy, gz = quat_rotation_vjp(np.float64(quats[n, 0]), np.float64(quats[n, 1]), np.float64(quats[n, 2]),
                                           np.float64(quats[n, 3]), g_R)  # fmt: skip
        g_quats[n, 0], g_quats[n, 1], g_quats[n, 2], g_quats[n, 3] = gw, gx, gy, gz
