"""numba kernels of the ``cpu`` backend: tile binning, forward and backward compositing.

Every kernel is generic over float32 and float64 (the latter for gradient checks).
Per-tile pixel state lives in one flat array of fields × tile pixels, a tile stored as
two 8-column halves (``HALF``); the pixel loops run branch-free over the rows of the
halves a Gaussian's screen box touches, so that LLVM vectorises them, and the
exponential is a polynomial (``exp_neg``) because libm's ``exp`` does not vectorise.
One pass per Gaussian composites up to 4 channels (``blend_rows``, ``backward_rows``);
more channels take separate passes. The packed row of the Gaussian a few places ahead
in the tile's list is prefetched, since rows are read in depth order, i.e. at random.
Workers pull tiles, heaviest first, from a shared atomic counter (``next_item``); the
threads that run them are ``numba_runtime.pool``'s, not numba's (OpenMP) thread pool.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic, overload

from avatarkit.numba_runtime.jit import FASTMATH, JIT, next_item

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
#: σ is clamped to [0, SIGMA_MAX] before exp(-σ). Beyond it alpha is far below 1/255 for
#: any opacity under 10⁶, and the clamp keeps every product a normal float: the
#: denormals that exp(-σ) of distant pixels would make cost ~100× per operation.
SIGMA_MAX = 20.0

#: Largest tile side the kernels take.
MAX_TILE = 16
#: Pixel-state fields lie S apart in one flat array. A compile-time stride lets LLVM
#: prove that fields never overlap inside a pixel loop, which it must know to vectorise.
S = MAX_TILE * MAX_TILE
# Field offsets, unsigned: numba wraps negative signed indices, and that select hides
# the affine index from LLVM's dependence analysis, so signed pixel loops stay scalar.
F_PX, F_PY, F_T, F_DONE, F_LAST, F_W, F_ACC, F_ACC1, F_ACC2, F_ACC3 = (np.uint64(k * S) for k in range(10))
B_PX, B_PY, B_T, B_LAST, B_K, B_U, B_ALPHA, B_TB, B_W, B_V, B_VIS, B_GC, B_GC1, B_GC2, B_GC3 = (
    np.uint64(k * S) for k in range(15)
)
N_FORWARD_FIELDS, N_BACKWARD_FIELDS = 6, 11  # fields before the per-channel ones
# Columns of the packed per-Gaussian rows the pixel kernels read: one row (a cache line
# for up to 8 channels) per Gaussian instead of five arrays, i.e. one cache miss per
# tile intersection instead of five.
G_MX, G_MY, G_A, G_B, G_C, G_O, G_RY, G_RX, G_COLOR = 0, 1, 2, 3, 4, 5, 6, 7, 8
#: Tiles are stored as column halves of HALF pixels × tile_size rows, each half row-major:
#: a Gaussian whose box misses half of a tile's columns costs half the evaluations,
#: and each run of rows in a half is still contiguous (one 8-float vector per row).
HALF = 8
#: The pixel loops ask for the packed row of the Gaussian this many places ahead in the
#: tile's list: rows are read in depth order, i.e. at random, and a large scene's table
#: does not fit the core's cache.
PREFETCH = 8


def like(x, value):
    """``value`` cast to the float type of ``x`` (a scalar or an array), inside kernels."""
    return value


@overload(like, inline="always")
def _like(x, value):
    ty = x.dtype if isinstance(x, types.Array) else x

    def impl(x, value):
        return ty(value)

    return impl


@intrinsic
def _f32_from_bits(typingctx, bits):
    """Reinterprets int32 bits as a float32 (vectorisable, unlike a memory view)."""
    if bits != types.int32:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.int32), codegen


def exp_neg(s):
    """exp(-s) for s ≥ 0."""
    return math.exp(-s)


@overload(exp_neg, inline="always", jit_options={"fastmath": FASTMATH, "error_model": "numpy"})
def _exp_neg(s):
    if s != types.float32:
        return lambda s: math.exp(-s)

    def impl(s):
        # exp(-s) = 2^n · e^r with n = round(-s / ln 2) and |r| ≤ ln 2 / 2; ln 2 is split in
        # two (Cody-Waite) so r is exact, and a degree-7 Taylor polynomial gives e^r to
        # ~1 ulp. s is capped so 2^n stays a normal float.
        s = min(s, np.float32(80.0))
        # np.floor keeps float32 (math.floor would go through int64 and halve the SIMD width).
        n = np.floor(s * np.float32(-1.4426950408889634) + np.float32(0.5))
        r = n * np.float32(-0.693145751953125) - s
        r = n * np.float32(-1.428606765330187e-06) + r
        p = np.float32(1.0 / 5040.0)
        p = p * r + np.float32(1.0 / 720.0)
        p = p * r + np.float32(1.0 / 120.0)
        p = p * r + np.float32(1.0 / 24.0)
        p = p * r + np.float32(1.0 / 6.0)
        p = p * r + np.float32(0.5)
        p = p * r + np.float32(1.0)
        p = p * r + np.float32(1.0)
        return p * _f32_from_bits(np.int32((np.int32(n) + np.int32(127)) << np.int32(23)))

    return impl


@intrinsic
def f32_bits(typingctx, value):
    """The bits of a float32 as an int32 (what ``ndarray.view`` does, for a scalar)."""
    if value != types.float32:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(32))

    return types.int32(types.float32), codegen


@intrinsic
def _prefetch_row(typingctx, table, row):
    """Asks the cache for row ``row`` of a 2D array (a hint: never faults, no effect on results)."""
    if not (isinstance(table, types.Array) and table.ndim == 2 and isinstance(row, types.Integer)):
        return None

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        offset = builder.mul(args[1], builder.extract_value(ary.strides, 0))
        ptr = builder.gep(builder.bitcast(ary.data, ir.IntType(8).as_pointer()), [offset])
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [ir.IntType(8).as_pointer(), i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0")
        builder.call(fn, [ptr, i32(0), i32(3), i32(1)])  # read, keep in every level, data
        return context.get_dummy_value()

    return types.none(table, types.intp), codegen


# ---------------------------------------------------------------------------- binning


@numba.njit(**JIT)
def bin_intersections(rects, keys, n_listed, n_gauss, tile_width, tile_height, n_images):
    """Counting sort of (tile, Gaussian) pairs into gsplat's layout, every tile front to back.

    Binning is serial on purpose: a few ms at 100k Gaussians, where another barrier
    would cost a scheduler time slice whenever other processes hold the cores.

    Args:
        rects: tile rectangle [x0, y0, x1, y1) of every Gaussian. [C*N, 4] int32
        keys: ascending (float32 depth bits) << 32 | flat index; the first ``n_listed`` are on screen. [C*N] int64
        n_listed: Gaussians with at least one tile.
        n_gauss: Gaussians per image, N.
        tile_width: tiles across.
        tile_height: tiles down.
        n_images: cameras, C.

    Returns:
        Tile run starts with the total appended [C*TH*TW + 1] int64, flatten_ids [M] int32
        and isect_ids [M] int64.
    """
    per_image = tile_width * tile_height
    offsets = np.zeros(n_images * per_image + 1, np.int64)
    for g in range(rects.shape[0]):
        base = (g // n_gauss) * per_image + 1
        for ty in range(rects[g, 1], rects[g, 3]):
            for tx in range(rects[g, 0], rects[g, 2]):
                offsets[base + ty * tile_width + tx] += 1
    for t in range(1, offsets.size):
        offsets[t] += offsets[t - 1]
    flat_ids = np.empty(offsets[-1], np.int32)
    isect_ids = np.empty(offsets[-1], np.int64)
    cursor = offsets[:-1].copy()
    for i in range(n_listed):
        g = keys[i] & 0xFFFFFFFF
        bits = keys[i] >> 32
        base = (g // n_gauss) * per_image
        for ty in range(rects[g, 1], rects[g, 3]):
            for tx in range(rects[g, 0], rects[g, 2]):
                t = base + ty * tile_width + tx
                k = cursor[t]
                flat_ids[k] = g
                isect_ids[k] = (t << 32) | bits
                cursor[t] = k + 1
    return offsets, flat_ids, isect_ids


@numba.njit(**JIT)
def heaviest_first(costs):
    """Work items in order of decreasing cost (ties by index), for ``next_item``. [T] int64"""
    return np.argsort(-costs, kind="mergesort")


@numba.njit(inline="always", **JIT)
def row_span(my, ry, y0, tile_size, height):
    """Rows of a tile whose pixel centres lie inside a Gaussian's screen box: [r0, r1)."""
    top = my - like(my, ry) - like(my, y0) - like(my, 0.5)
    bottom = my + like(my, ry) - like(my, y0) - like(my, 0.5)
    r0 = max(math.ceil(top), 0)
    r1 = min(math.floor(bottom) + 1, tile_size, height - y0)
    return r0, r1


@numba.njit(inline="always", **JIT)
def half_span(mx, rx, x0, tile_size, width):
    """Column halves [h0, h1) of a tile that hold pixel centres inside a Gaussian's screen box."""
    c0, c1 = row_span(mx, rx, x0, tile_size, width)  # the same rule along x
    if c0 >= c1:
        return 0, 0
    return c0 // HALF, (c1 - 1) // HALF + 1


@numba.njit(inline="always", **JIT)
def pixel_xy(p, x0, y0, tile_size):
    """Image x, y of tile pixel ``p`` and whether it lies inside the tile (column halves layout)."""
    per_half = tile_size * HALF
    h, r = p // per_half, p % per_half
    col = h * HALF + r % HALF
    return x0 + col, y0 + r // HALF, col < tile_size


@numba.njit(inline="always", **JIT)
def tile_pixel_count(tile_size):
    """Pixel slots of a tile: whole column halves of ``HALF`` columns × ``tile_size`` rows."""
    return (tile_size + HALF - 1) // HALF * tile_size * HALF


# ---------------------------------------------------------------------------- forward


@numba.njit(inline="always", **JIT)
def channel(base, d):
    """Offset of channel ``d`` of a per-channel field group starting at ``base``."""
    return base + np.uint64(d) * np.uint64(S)


@numba.njit(**JIT)
def init_forward_state(st, x0, y0, tile_size, width, height, n_channels):
    """Pixel centres, T = 1, nothing accumulated; pixels past the image or tile edge start done.

    Returns:
        How many pixels start done.
    """
    n_done = 0
    for p in range(tile_pixel_count(tile_size)):
        (x, y, in_tile), q = pixel_xy(p, x0, y0, tile_size), np.uint64(p)
        st[F_PX + q] = like(st, x) + like(st, 0.5)
        st[F_PY + q] = like(st, y) + like(st, 0.5)
        st[F_T + q] = like(st, 1.0)
        outside = x >= width or y >= height or not in_tile
        st[F_DONE + q] = like(st, 1.0) if outside else like(st, 0.0)
        n_done += 1 if outside else 0
        st[F_LAST + q] = like(st, 0.0)
        for d in range(n_channels):
            st[channel(F_ACC, d) + q] = 0
    return n_done


@numba.njit(inline="always", **JIT)
def blend_rows(st, p0, p1, mx, my, a, b, c, o, rank, nc, c0, c1, c2, c3):
    """One Gaussian over pixels [p0, p1) of a tile: T, done and last updated, colour accumulated.

    ``nc`` (a literal at every call, so the channel branches fold away) is how many
    of the colours ``c0..c3`` to accumulate; with ``nc`` = 0 the weights go to F_W for
    ``accumulate_rows`` instead.

    Returns:
        Pixels that stopped blending at this Gaussian.
    """
    ha, hc = like(a, 0.5) * a, like(c, 0.5) * c
    zero, one = like(a, 0.0), like(a, 1.0)
    alpha_min, alpha_max, t_min = like(a, ALPHA_MIN), like(a, ALPHA_MAX), like(a, T_MIN)
    sigma_max = like(a, SIGMA_MAX)
    stopped = zero  # a float count: an integer one would be int64 and halve the SIMD width
    for p in range(np.uint64(p0), np.uint64(p1)):
        dx = st[F_PX + p] - mx
        dy = st[F_PY + p] - my
        sigma = dx * (ha * dx + b * dy) + hc * dy * dy
        alpha = min(alpha_max, o * exp_neg(min(max(sigma, zero), sigma_max)))
        T = st[F_T + p]
        T_next = T * (one - alpha)
        use = (sigma >= zero) & (alpha >= alpha_min) & (st[F_DONE + p] == zero)
        stop = use & (T_next < t_min)
        keep = use & (T_next >= t_min)
        w = alpha * T if keep else zero
        st[F_T + p] = T_next if keep else T
        st[F_DONE + p] = one if stop else st[F_DONE + p]
        st[F_LAST + p] = rank if keep else st[F_LAST + p]
        stopped += one if stop else zero
        if nc == 0:
            st[F_W + p] = w
        if nc > 0:
            st[F_ACC + p] += w * c0
        if nc > 1:
            st[F_ACC1 + p] += w * c1
        if nc > 2:
            st[F_ACC2 + p] += w * c2
        if nc > 3:
            st[F_ACC3 + p] += w * c3
    return int(stopped)


@numba.njit(inline="always", **JIT)
def accumulate_rows(st, p0, p1, d, col):
    """Adds weight × colour of one channel over pixels [p0, p1) (more than 4 channels)."""
    acc = channel(F_ACC, d)
    for p in range(np.uint64(p0), np.uint64(p1)):
        st[acc + p] += st[F_W + p] * col


@numba.njit(inline="always", **JIT)
def blend_gaussian(st, p0, p1, pack, g, D, rank, nc):
    """``blend_rows`` of Gaussian ``g`` with its ``D`` colours; ``nc`` (a literal) is ``D``
    where a fused pass exists (1, 3, 4), else 0."""
    mx, my, a, b, c, o = pack[g, G_MX], pack[g, G_MY], pack[g, G_A], pack[g, G_B], pack[g, G_C], pack[g, G_O]
    k = G_COLOR
    if nc == 3:
        return blend_rows(st, p0, p1, mx, my, a, b, c, o, rank, 3, pack[g, k], pack[g, k + 1], pack[g, k + 2], 0.0)
    if nc == 4:
        return blend_rows(st, p0, p1, mx, my, a, b, c, o, rank, 4, pack[g, k], pack[g, k + 1], pack[g, k + 2],
                          pack[g, k + 3])  # fmt: skip
    if nc == 1:
        return blend_rows(st, p0, p1, mx, my, a, b, c, o, rank, 1, pack[g, k], 0.0, 0.0, 0.0)
    n = blend_rows(st, p0, p1, mx, my, a, b, c, o, rank, 0, 0.0, 0.0, 0.0, 0.0)
    for d in range(D):
        accumulate_rows(st, p0, p1, d, pack[g, k + d])
    return n


@numba.njit(inline="always", **JIT)
def forward_walk(t, st, pack, offsets, flat_ids, x0, y0, tile_size, width, height, n_done, P, D, nc):
    """Tile ``t``'s list front to back until every pixel stopped (``nc`` as in ``blend_gaussian``)."""
    per_half = tile_size * HALF
    start, end = offsets[t], offsets[t + 1]
    for j in range(start, end):
        if n_done == P:
            break
        if j + PREFETCH < end:
            _prefetch_row(pack, flat_ids[j + PREFETCH])
        g = flat_ids[j]
        r0, r1 = row_span(pack[g, G_MY], pack[g, G_RY], y0, tile_size, height)
        h0, h1 = half_span(pack[g, G_MX], pack[g, G_RX], x0, tile_size, width)
        for h in range(h0, h1 if r0 < r1 else h0):
            p0, p1 = h * per_half + r0 * HALF, h * per_half + r1 * HALF
            n_done += blend_gaussian(st, p0, p1, pack, g, D, like(st, j - start + 1), nc)


@numba.njit(**JIT)
def forward_tile(t, st, pack, offsets, flat_ids, bg, width, height, tile_size, tile_width, tile_height,
                 out_color, out_T, out_last):  # fmt: skip
    """Composites one tile front to back and writes its pixels; returns its deepest blended rank."""
    P, D = tile_pixel_count(tile_size), bg.shape[1]
    per_image = tile_width * tile_height
    cam, ty, tx = t // per_image, (t % per_image) // tile_width, t % tile_width
    x0, y0 = tx * tile_size, ty * tile_size
    n_done = init_forward_state(st, x0, y0, tile_size, width, height, D)
    # One copy of the walk per fused channel count, so that no branch on D sits in it.
    if D == 3:
        forward_walk(t, st, pack, offsets, flat_ids, x0, y0, tile_size, width, height, n_done, P, D, 3)
    elif D == 4:
        forward_walk(t, st, pack, offsets, flat_ids, x0, y0, tile_size, width, height, n_done, P, D, 4)
    elif D == 1:
        forward_walk(t, st, pack, offsets, flat_ids, x0, y0, tile_size, width, height, n_done, P, D, 1)
    else:
        forward_walk(t, st, pack, offsets, flat_ids, x0, y0, tile_size, width, height, n_done, P, D, 0)
    deepest = 0
    for p in range(P):
        (x, y, in_tile), q = pixel_xy(p, x0, y0, tile_size), np.uint64(p)
        if x < width and y < height and in_tile:
            T, last = st[F_T + q], np.int32(st[F_LAST + q])
            out_T[cam, y, x] = T
            out_last[cam, y, x] = last
            deepest = max(deepest, last)
            for d in range(D):
                out_color[cam, y, x, d] = st[channel(F_ACC, d) + q] + T * bg[cam, d]
    return deepest


@numba.njit(**JIT)
def forward_worker(counter, work, pack, offsets, flat_ids, bg, width, height, tile_size, tile_width, tile_height,
                   out_color, out_T, out_last, deepest):  # fmt: skip
    """One worker of the forward pass: composites tiles of ``work`` until none is left.

    Args:
        counter: shared work counter (``next_item``). [1] int64
        work: tiles, heaviest first. [T] int64
        pack: per Gaussian: centre, conic, opacity, box half height, features (columns G_*). [G, K]
        offsets: tile run starts, total appended. [T + 1] int64
        flat_ids: sorted Gaussian ids per tile. [M] int32
        bg: backgrounds. [C, D]
        width: image width.
        height: image height.
        tile_size: tile side.
        tile_width: tiles across.
        tile_height: tiles down.
        out_color: composited features, background included. [C, H, W, D]
        out_T: final transmittance. [C, H, W]
        out_last: per pixel, 1 + the tile-list rank of the last blended Gaussian (0: none). [C, H, W] int32
        deepest: per tile, the deepest rank any of its pixels blended: the backward pass's work. [T] int64
    """
    st = np.empty((N_FORWARD_FIELDS + bg.shape[1]) * S, pack.dtype)
    while True:
        i = next_item(counter, work.size)
        if i < 0:
            break
        deepest[work[i]] = forward_tile(work[i], st, pack, offsets, flat_ids, bg, width, height, tile_size,
                                        tile_width, tile_height, out_color, out_T, out_last)  # fmt: skip


# ---------------------------------------------------------------------------- backward


@numba.njit(**JIT)
def init_backward_state(st, cam, x0, y0, tile_size, width, height, bg, g_color, g_alpha, out_T, out_last):
    """Per-pixel state for the back-to-front walk; returns the deepest rank any pixel blended.

    T starts at the final transmittance and U at zero. B_K holds the pixel's
    d loss / d T_final, i.e. ``∂L/∂alpha - ∂L/∂C · bg``, times T_final.
    """
    D = bg.shape[1]
    deepest = 0
    for p in range(tile_pixel_count(tile_size)):
        (x, y, in_tile), q = pixel_xy(p, x0, y0, tile_size), np.uint64(p)
        st[B_PX + q] = like(st, x) + like(st, 0.5)
        st[B_PY + q] = like(st, y) + like(st, 0.5)
        inside = x < width and y < height and in_tile
        T = out_T[cam, y, x] if inside else like(st, 1.0)
        last = out_last[cam, y, x] if inside else 0
        deepest = max(deepest, last)
        k = g_alpha[cam, y, x] if inside else like(st, 0.0)
        for d in range(D):
            gcd = g_color[cam, y, x, d] if inside else like(st, 0.0)
            st[channel(B_GC, d) + q] = gcd
            k -= gcd * bg[cam, d]
        st[B_T + q] = T
        st[B_LAST + q] = like(st, last)
        st[B_K + q] = k * T
        st[B_U + q] = 0
    return deepest


@numba.njit(inline="always", **JIT)
def backward_rows(st, p0, p1, mx, my, a, b, c, o, rank, nc, c0, c1, c2, c3):
    """One Gaussian, back to front, over pixels [p0, p1), for up to 4 channels in one pass.

    Recomputes alpha, recovers the transmittance in front of the Gaussian, and with
    V = ∂L/∂C · colour of this Gaussian and U the same for the colour blended behind it
    (normalised), takes ∂L/∂alpha = T_front (V - U) + B_K / (1 - alpha) on to σ, the
    opacity, centre and conic. ``nc`` is a literal at every call, as in ``blend_rows``.

    Returns:
        d L / d (mean x, mean y, conic a, b, c, opacity, colours 0..3) summed over the pixels.
    """
    ha, hc = like(a, 0.5) * a, like(c, 0.5) * c
    zero, one, half = like(a, 0.0), like(a, 1.0), like(a, 0.5)
    alpha_min, alpha_max, sigma_max = like(a, ALPHA_MIN), like(a, ALPHA_MAX), like(a, SIGMA_MAX)
    g_mx, g_my, g_a, g_b, g_c, g_o = zero, zero, zero, zero, zero, zero
    g0, g1, g2, g3 = zero, zero, zero, zero
    for p in range(np.uint64(p0), np.uint64(p1)):
        dx = st[B_PX + p] - mx
        dy = st[B_PY + p] - my
        sigma = dx * (ha * dx + b * dy) + hc * dy * dy
        vis = exp_neg(min(max(sigma, zero), sigma_max))
        alpha = min(alpha_max, o * vis)
        used = (rank < st[B_LAST + p]) & (sigma >= zero) & (alpha >= alpha_min)
        alpha = alpha if used else zero
        ra = one / (one - alpha)
        T_front = st[B_T + p] * ra
        w = alpha * T_front
        gc0 = st[B_GC + p]
        V = c0 * gc0
        g0 += w * gc0
        if nc > 1:
            gc1 = st[B_GC1 + p]
            V += c1 * gc1
            g1 += w * gc1
        if nc > 2:
            gc2 = st[B_GC2 + p]
            V += c2 * gc2
            g2 += w * gc2
        if nc > 3:
            gc3 = st[B_GC3 + p]
            V += c3 * gc3
            g3 += w * gc3
        U = st[B_U + p]
        g_alpha = T_front * (V - U) + st[B_K + p] * ra
        # No gradient where the pixel skipped this Gaussian or alpha sat at its clamp.
        g_alpha = g_alpha if used & (o * vis <= alpha_max) else zero
        g_o += g_alpha * vis
        g_sigma = -g_alpha * o * vis
        g_mx -= g_sigma * (a * dx + b * dy)
        g_my -= g_sigma * (b * dx + c * dy)
        g_a += g_sigma * half * dx * dx
        g_b += g_sigma * dx * dy
        g_c += g_sigma * half * dy * dy
        st[B_U + p] = alpha * V + (one - alpha) * U
        st[B_T + p] = T_front
    return g_mx, g_my, g_a, g_b, g_c, g_o, g0, g1, g2, g3


@numba.njit(inline="always", **JIT)
def unblend_rows(st, p0, p1, mx, my, a, b, c, o, rank):
    """Pass A of one Gaussian: recompute alpha, recover T in front of it, its weights."""
    ha, hc = like(a, 0.5) * a, like(c, 0.5) * c
    zero, one = like(a, 0.0), like(a, 1.0)
    alpha_min, alpha_max, sigma_max = like(a, ALPHA_MIN), like(a, ALPHA_MAX), like(a, SIGMA_MAX)
    for p in range(np.uint64(p0), np.uint64(p1)):
        dx = st[B_PX + p] - mx
        dy = st[B_PY + p] - my
        sigma = dx * (ha * dx + b * dy) + hc * dy * dy
        vis = exp_neg(min(max(sigma, zero), sigma_max))
        alpha = min(alpha_max, o * vis)
        used = (rank < st[B_LAST + p]) & (sigma >= zero) & (alpha >= alpha_min)
        T = st[B_T + p]
        T_front = T / (one - alpha)
        st[B_ALPHA + p] = alpha if used else zero
        st[B_TB + p] = T_front if used else T
        st[B_W + p] = alpha * T_front if used else zero
        st[B_V + p] = zero
        st[B_VIS + p] = vis


@numba.njit(inline="always", **JIT)
def channel_grads(st, p0, p1, d, col):
    """Pass B, one channel: d L / d colour, and V += colour · d L / d pixel colour."""
    gc = channel(B_GC, d)
    g_col = like(col, 0.0)
    for p in range(np.uint64(p0), np.uint64(p1)):
        gcd = st[gc + p]
        g_col += st[B_W + p] * gcd
        st[B_V + p] += col * gcd
    return g_col


@numba.njit(inline="always", **JIT)
def geometry_grads(st, p0, p1, mx, my, a, b, c, o):
    """Pass C: alpha gradient on to σ and opacity, σ on to centre and conic; T, U step forward.

    With V = ∂L/∂C · colour of this Gaussian and U the same for the colour blended behind
    it (normalised), ∂L/∂alpha = T_front (V - U) + B_K / (1 - alpha).

    Returns:
        d L / d (mean x, mean y, conic a, b, c, opacity) summed over the pixels.
    """
    zero, one, half, alpha_max = like(a, 0.0), like(a, 1.0), like(a, 0.5), like(a, ALPHA_MAX)
    g_mx, g_my, g_a, g_b, g_c, g_o = zero, zero, zero, zero, zero, zero
    for p in range(np.uint64(p0), np.uint64(p1)):
        alpha, T_front, vis = st[B_ALPHA + p], st[B_TB + p], st[B_VIS + p]
        V, U = st[B_V + p], st[B_U + p]
        g_alpha = T_front * (V - U) + st[B_K + p] / (one - alpha)
        # No gradient where the pixel skipped this Gaussian or alpha sat at its clamp.
        g_alpha = g_alpha if (alpha > zero) & (o * vis <= alpha_max) else zero
        g_o += g_alpha * vis
        g_sigma = -g_alpha * o * vis
        dx = st[B_PX + p] - mx
        dy = st[B_PY + p] - my
        g_mx -= g_sigma * (a * dx + b * dy)
        g_my -= g_sigma * (b * dx + c * dy)
        g_a += g_sigma * half * dx * dx
        g_b += g_sigma * dx * dy
        g_c += g_sigma * half * dy * dy
        st[B_U + p] = alpha * V + (one - alpha) * U
        st[B_T + p] = T_front
    return g_mx, g_my, g_a, g_b, g_c, g_o


@numba.njit(**JIT)
def backward_tile(t, st, pack, offsets, flat_ids, bg, width, height, tile_size, tile_width, tile_height,
                  g_color, g_alpha, out_T, out_last, buf):  # fmt: skip
    """Walks one tile back to front, writing each intersection's gradient row into ``buf``."""
    D = bg.shape[1]
    per_image = tile_width * tile_height
    cam, ty, tx = t // per_image, (t % per_image) // tile_width, t % tile_width
    x0, y0 = tx * tile_size, ty * tile_size
    deepest = init_backward_state(st, cam, x0, y0, tile_size, width, height, bg, g_color, g_alpha, out_T, out_last)
    buf[offsets[t] : offsets[t + 1], :] = 0
    if D == 3:
        backward_walk(t, st, pack, offsets, flat_ids, x0, y0, tile_size, width, height, deepest, buf, D, 3)
    elif D == 4:
        backward_walk(t, st, pack, offsets, flat_ids, x0, y0, tile_size, width, height, deepest, buf, D, 4)
    elif D == 1:
        backward_walk(t, st, pack, offsets, flat_ids, x0, y0, tile_size, width, height, deepest, buf, D, 1)
    else:
        backward_walk(t, st, pack, offsets, flat_ids, x0, y0, tile_size, width, height, deepest, buf, D, 0)


@numba.njit(inline="always", **JIT)
def backward_walk(t, st, pack, offsets, flat_ids, x0, y0, tile_size, width, height, deepest, buf, D, nc):
    """Tile ``t``'s list back to front from its deepest blended rank (``nc`` as in ``blend_gaussian``)."""
    per_half = tile_size * HALF
    start = offsets[t]
    for j in range(start + deepest - 1, start - 1, -1):
        if j - PREFETCH >= start:
            _prefetch_row(pack, flat_ids[j - PREFETCH])
        g = flat_ids[j]
        r0, r1 = row_span(pack[g, G_MY], pack[g, G_RY], y0, tile_size, height)
        h0, h1 = half_span(pack[g, G_MX], pack[g, G_RX], x0, tile_size, width)
        for h in range(h0, h1 if r0 < r1 else h0):
            p0, p1 = h * per_half + r0 * HALF, h * per_half + r1 * HALF
            unblend_gaussian(st, p0, p1, pack, g, D, like(st, j - start), buf, j, nc)


@numba.njit(inline="always", **JIT)
def unblend_gaussian(st, p0, p1, pack, g, D, rank, buf, j, nc):
    """Adds Gaussian ``g``'s gradients over pixels [p0, p1) to intersection row ``buf[j]``
    (``nc`` as in ``blend_gaussian``)."""
    mx, my, a, b, c, o = pack[g, G_MX], pack[g, G_MY], pack[g, G_A], pack[g, G_B], pack[g, G_C], pack[g, G_O]
    k = G_COLOR
    if nc > 0:
        if nc == 3:
            sums = backward_rows(st, p0, p1, mx, my, a, b, c, o, rank, 3, pack[g, k], pack[g, k + 1],
                                 pack[g, k + 2], 0.0)  # fmt: skip
        elif nc == 4:
            sums = backward_rows(st, p0, p1, mx, my, a, b, c, o, rank, 4, pack[g, k], pack[g, k + 1],
                                 pack[g, k + 2], pack[g, k + 3])  # fmt: skip
        else:
            sums = backward_rows(st, p0, p1, mx, my, a, b, c, o, rank, 1, pack[g, k], 0.0, 0.0, 0.0)
        for i in range(6 + D):
            buf[j, i] += sums[i]
        return
    unblend_rows(st, p0, p1, mx, my, a, b, c, o, rank)
    for d in range(D):
        buf[j, 6 + d] += channel_grads(st, p0, p1, d, pack[g, k + d])
    g_mx, g_my, g_a, g_b, g_c, g_o = geometry_grads(st, p0, p1, mx, my, a, b, c, o)
    buf[j, 0] += g_mx
    buf[j, 1] += g_my
    buf[j, 2] += g_a
    buf[j, 3] += g_b
    buf[j, 4] += g_c
    buf[j, 5] += g_o


@numba.njit(**JIT)
def backward_worker(counter, work, pack, offsets, flat_ids, bg, width, height, tile_size, tile_width, tile_height,
                    g_color, g_alpha, out_T, out_last, buf):  # fmt: skip
    """One worker of the backward pass; arguments as ``forward_worker`` plus the upstream gradients.

    Args:
        g_color: d L / d rendered features. [C, H, W, D]
        g_alpha: d L / d rendered alpha. [C, H, W]
        buf: out: one gradient row per intersection, d L / d (mean x, mean y, a, b, c,
            opacity, features). [M, 6 + D]
    """
    st = np.empty((N_BACKWARD_FIELDS + bg.shape[1]) * S, pack.dtype)
    while True:
        i = next_item(counter, work.size)
        if i < 0:
            break
        backward_tile(work[i], st, pack, offsets, flat_ids, bg, width, height, tile_size, tile_width, tile_height,
                      g_color, g_alpha, out_T, out_last, buf)  # fmt: skip


@numba.njit(**JIT)
def gather_grads(buf, flat_ids, g_means2d, g_conics, g_opac, g_feats):
    """Sums intersection rows per Gaussian, in intersection order (so deterministic).

    Serial: about a millisecond at 200k intersections, less than a parallel pass costs
    on two cores.

    Args:
        buf: per-intersection gradients. [M, 6 + D]
        flat_ids: Gaussian of each intersection. [M] int32
        g_means2d: out, zeroed here. [C*N, 2]
        g_conics: out. [C*N, 3]
        g_opac: out. [C*N]
        g_feats: out. [C*N, D]
    """
    g_means2d[:] = 0
    g_conics[:] = 0
    g_opac[:] = 0
    g_feats[:] = 0
    D = g_feats.shape[1]
    for j in range(flat_ids.size):
        g = flat_ids[j]
        g_means2d[g, 0] += buf[j, 0]
        g_means2d[g, 1] += buf[j, 1]
        g_conics[g, 0] += buf[j, 2]
        g_conics[g, 1] += buf[j, 3]
        g_conics[g, 2] += buf[j, 4]
        g_opac[g] += buf[j, 5]
        for d in range(D):
            g_feats[g, d] += buf[j, 6 + d]
