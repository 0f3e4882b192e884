"""Rasterizer benchmark: every backend and a naive tile-padded PyTorch peer, four scene sizes.

    python benchmarks/bench_rasterizer.py            # CPU backends, writes docs
    python benchmarks/bench_rasterizer.py --device cuda --backends gsplat torch --no-write
    python benchmarks/bench_rasterizer.py --device cuda --backends gsplat --forward-only \
        --sizes 100000x1080 --width 1920          # frames per second at 1080p

Times forward (inference, no autograd) and forward+backward (a random-weighted sum of
the image and alpha, gradients to every input) on ``rasterizer_scenes.avatar_scene``.
Writes the ``## Rasterizer`` section of ``docs/benchmarks.md`` and
``docs/img/rasterizer_scaling.png``.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import platform
import subprocess
import re
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
#: OpenMP wait policy as this process started; ``import avatarkit`` then sets its default
#: before torch loads, as the avatarkit command line does, so the timings are a user's.
STARTING_POLICY = os.environ.get("OMP_WAIT_POLICY")
import avatarkit  # noqa: E402,F401

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import Tensor  # noqa: E402

from rasterizer_scenes import avatar_scene  # noqa: E402

from avatarkit.rasterizers import rasterize  # noqa: E402
from avatarkit.rasterizers.binning import bin_gaussians, tile_grid  # noqa: E402
from avatarkit.rasterizers.projection import ALPHA_MIN, project_gaussians  # noqa: E402
from avatarkit.rasterizers.torch_backend import ALPHA_MAX, T_MIN, tile_pixels, untile  # noqa: E402

DOC = ROOT / "docs" / "benchmarks.md"
PLOT = ROOT / "docs" / "img" / "rasterizer_scaling.png"
SIZES = [(2_000, 64), (10_000, 128), (50_000, 256), (100_000, 512)]
GRAD_KEYS = ("means", "quats", "scales", "opacities", "colors")
#: The naive peer is skipped where its padded tensors would pass this many bytes...
NAIVE_MAX_BYTES = 6e9
#: ... or its forward+backward this many seconds (extrapolated from the smaller sizes).
NAIVE_MAX_SECONDS = 60.0


def naive_rasterize(means, quats, scales, opacities, colors, viewmats, Ks, width, height, tile_size=16):
    """The peer: every tile's Gaussian list padded to the longest one, autograd through
    [tiles, longest list, tile pixels] tensors. Same projection and compositing rules."""
    proj = project_gaussians(means, quats, scales, None, opacities, viewmats, Ks, width, height)
    bins = bin_gaussians(proj.means2d, proj.radii, proj.depths, width, height, tile_size)
    C, N = proj.depths.shape
    tw, th = tile_grid(width, height, tile_size)
    starts = bins.isect_offsets.reshape(-1).long()
    counts = torch.diff(starts, append=starts.new_tensor([bins.flatten_ids.numel()]))
    L = max(int(counts.max()), 1)
    slot = starts[:, None] + torch.arange(L)  # [T, L]
    valid = torch.arange(L) < counts[:, None]
    gid = bins.flatten_ids.long()[slot.clamp(max=max(bins.flatten_ids.numel() - 1, 0))]  # [T, L]
    flat = lambda t: t.reshape(C * N, -1)[gid]  # noqa: E731
    mean, conic, col, opac = flat(proj.means2d), flat(proj.conics), flat(colors[None].expand(C, -1, -1)), flat(proj.opacities)
    pix = tile_pixels(tw, th, tile_size, means).repeat(C, 1, 1)  # [T, P, 2]
    dx = pix[:, None, :, 0] - mean[..., 0, None]  # [T, L, P]
    dy = pix[:, None, :, 1] - mean[..., 1, None]
    sigma = 0.5 * (conic[..., 0, None] * dx * dx + conic[..., 2, None] * dy * dy) + conic[..., 1, None] * dx * dy
    alpha = torch.clamp(opac * torch.exp(-sigma.clamp_min(0)), max=ALPHA_MAX)
    alpha = torch.where(valid[..., None] & (sigma >= 0) & (alpha >= ALPHA_MIN), alpha, torch.zeros_like(alpha))
    T_run = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha], 1), 1)  # [T, L + 1, P]
    keep = T_run[:, 1:] >= T_MIN
    weights = alpha * T_run[:, :-1] * keep
    image = torch.einsum("tlp,tld->tpd", weights, col)  # [T, P, D]
    T_final = T_run.gather(1, keep.sum(1, keepdim=True)).squeeze(1)  # [T, P]
    return untile(image, C, th, tw, tile_size, height, width), untile(1 - T_final[..., None], C, th, tw, tile_size, height, width)


def naive_footprint(scene) -> tuple[float, int]:
    """Bytes of one padded [T, L, P] float tensor, and T·L·P, without running the peer."""
    with torch.no_grad():
        proj = project_gaussians(scene["means"], scene["quats"], scene["scales"], None, scene["opacities"],
                                 scene["viewmats"], scene["Ks"], scene["width"], scene["height"])  # fmt: skip
        bins = bin_gaussians(proj.means2d, proj.radii, proj.depths, scene["width"], scene["height"], 16)
    starts = bins.isect_offsets.reshape(-1).long()
    counts = torch.diff(starts, append=starts.new_tensor([bins.flatten_ids.numel()]))
    elems = starts.numel() * int(counts.max()) * 256
    return elems * 4.0, elems


def render(backend: str, scene: dict) -> tuple[Tensor, Tensor]:
    if backend == "naive":
        return naive_rasterize(**scene)
    colors, alphas, _ = rasterize(**scene, backend=backend)
    return colors, alphas


def timed(fn, repeats: int) -> tuple[float, float]:
    """(fastest, median) wall time of ``fn`` in milliseconds, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return min(times), statistics.median(times)


def peak_rss_mb(fn) -> float | None:
    """Peak resident memory above the level before ``fn``, in MB (Linux; None elsewhere).

    Counts what numba's runtime allocates too, which tracemalloc cannot see.
    """
    try:
        # Hand freed heap pages back first, so the baseline is live memory, not allocator slack.
        ctypes.CDLL("libc.so.6").malloc_trim(0)
        Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS
    except OSError:
        return None
    rss = lambda key: int(re.search(rf"{key}:\s+(\d+) kB", Path("/proc/self/status").read_text()).group(1))  # noqa: E731
    before = rss("VmRSS")
    fn()
    return (rss("VmHWM") - before) / 1024


def forward_call(backend: str, scene: dict, device: str):
    """One inference render of ``scene``, waited for on a GPU, as a function of no arguments."""
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def forward():
        with torch.no_grad():
            render(backend, scene)
        sync()

    return forward


def bench_one(backend: str, scene: dict, repeats: int, device: str) -> dict:
    """Forward and forward+backward timings and peak memory of one backend on one scene."""
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    leaves = {k: scene[k].detach().clone().requires_grad_(True) for k in GRAD_KEYS}
    g = torch.Generator(device=device).manual_seed(0)
    with torch.no_grad():
        img, alpha = render(backend, scene)
    w_img = torch.rand(img.shape, generator=g, device=device)
    w_alpha = torch.rand(alpha.shape, generator=g, device=device)
    forward = forward_call(backend, scene, device)

    def forward_backward():
        c, a = render(backend, dict(scene, **leaves))
        ((c * w_img).sum() + (a * w_alpha).sum()).backward()
        sync()

    fwd = timed(forward, repeats)
    fb = timed(forward_backward, repeats)
    return {"fwd": fwd, "fb": fb, "mem": peak_rss_mb(forward_backward) if device == "cpu" else None}


def wide_scene(n: int, height: int, width: int | None) -> dict:
    """``avatar_scene(n, height)`` on a ``width`` × ``height`` image (None: square): the body
    keeps its share of the image height and the principal point moves to the new centre."""
    scene = avatar_scene(n, height)
    if width is not None:
        Ks = scene["Ks"].clone()  # [1, 3, 3]
        Ks[:, 0, 2] = width / 2
        scene.update(Ks=Ks, width=width)
    return scene


def forward_rates(backends: list[str], sizes, width: int | None, repeats: int, device: str) -> list[dict]:
    """Forward (inference) time of every backend at every size, and the frames per second
    it allows (1 / fastest call): rows of n, width, height, backend, fwd (fastest, median ms), fps."""
    rows = []
    for n, res in sizes:
        scene = {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in wide_scene(n, res, width).items()}
        for backend in backends:
            fastest, median = timed(forward_call(backend, scene, device), repeats)
            rows.append({"n": n, "width": scene["width"], "height": res, "backend": backend,
                         "fwd": [fastest, median], "fps": 1e3 / fastest})  # fmt: skip
            print(f"N={n:>6} {scene['width']}×{res} {backend:>6}: fwd {fastest:8.2f} ms (median {median:.2f})  "
                  f"{1e3 / fastest:8.1f} FPS", flush=True)  # fmt: skip
    return rows


def stage_profile(n: int, res: int, repeats: int) -> dict[str, float]:
    """The cpu backend's forward+backward split into its stages (``bench_rasterizer_profile``)."""
    from bench_rasterizer_profile import profile

    from avatarkit.numba_runtime.pool import usable_cores

    return profile(n, res, usable_cores(), repeats)


def pixel_evaluations(scene: dict) -> tuple[int, int, int, int]:
    """Intersections, Gaussian-pixel evaluations of the cpu kernels forward and backward, and
    how many of those pixels lie inside the screen boxes.

    The kernels evaluate, per tile intersection, the rows of each 8-column tile half
    that the Gaussian's screen box touches; forward walks a tile's list until every
    pixel stopped (counted here as the whole list), backward from the deepest blended rank.
    """
    from avatarkit.rasterizers import cpu_kernels as K

    colors, _, _ = rasterize(**dict(scene, means=scene["means"].detach().requires_grad_(True)), backend="cpu")
    node = colors.grad_fn  # PixelStage's context: the plan and the packed rows
    plan, pack = node.plan, node.pack
    offsets, fid = plan.offsets, plan.flat_ids
    tile = np.repeat(np.arange(offsets.size - 1), np.diff(offsets))
    per_image = plan.tile_width * plan.tile_height
    x0 = (tile % per_image) % plan.tile_width * plan.tile_size
    y0 = (tile % per_image) // plan.tile_width * plan.tile_size

    def span(m, r, o, limit):
        lo = np.maximum(np.ceil(m - r - o - 0.5), 0)
        hi = np.minimum(np.minimum(np.floor(m + r - o - 0.5) + 1, plan.tile_size), limit - o)
        return lo, hi

    r0, r1 = span(pack[fid, K.G_MY], pack[fid, K.G_RY], y0, plan.height)
    c0, c1 = span(pack[fid, K.G_MX], pack[fid, K.G_RX], x0, plan.width)
    halves = np.where(c1 > c0, (c1 - 1) // K.HALF - c0 // K.HALF + 1, 0)
    evals = np.maximum(r1 - r0, 0) * halves * K.HALF
    rank = np.arange(fid.size) - offsets[tile]
    in_box = np.maximum(r1 - r0, 0) * np.maximum(c1 - c0, 0)
    return int(fid.size), int(evals.sum()), int(evals[rank < node.deepest[tile]].sum()), int(in_box.sum())


def run(backends: list[str], sizes, repeats: int, device: str) -> tuple[list[dict], list[str]]:
    """Every backend at every size, one backend at a time (the fast ones first, so a quiet
    spell on a shared machine is spent on the measurements that are short)."""
    notes: list[str] = []
    scenes = {}
    rows = []
    for n, res in sizes:
        scene = {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in avatar_scene(n, res).items()}
        with torch.no_grad():
            _, alphas, meta = rasterize(**scene, backend=next((b for b in backends if b != "naive"), "torch"))
        scenes[n, res] = scene
        rows.append({"n": n, "res": res, "M": int(meta["flatten_ids"].numel()), "coverage": float(alphas.mean())})
    for backend in backends:
        naive_rate = None  # seconds of naive forward+backward per padded element
        for row in rows:
            n, res, scene = row["n"], row["res"], scenes[row["n"], row["res"]]
            if backend == "naive":
                nbytes, elems = naive_footprint(scene)
                eta = None if naive_rate is None else naive_rate * elems
                if nbytes * 16 > NAIVE_MAX_BYTES or (eta is not None and eta > NAIVE_MAX_SECONDS):
                    why = f"~{nbytes * 16 / 1e9:.0f} GB of padded tensors" if nbytes * 16 > NAIVE_MAX_BYTES else f"~{eta:.0f} s per call"
                    notes.append(f"naive peer skipped at ({n}, {res}²): {why} (estimated)")
                    continue
            reps = {"torch": max(3, repeats // 3), "naive": 3}.get(backend, repeats)
            row[backend] = bench_one(backend, scene, reps, device)
            if backend == "naive":
                naive_rate = row[backend]["fb"][0] / 1e3 / elems
            print(f"N={n:>6} {res}² {backend:>6}: fwd {row[backend]['fwd'][0]:8.1f} ms  "
                  f"fwd+bwd {row[backend]['fb'][0]:8.1f} ms  peak {row[backend]['mem']} MB", flush=True)
    if device == "cpu" and "cpu" in backends:
        for row in rows:
            row["stages"] = stage_profile(row["n"], row["res"], repeats)
    return rows, notes


def load_average() -> str:
    return " / ".join(f"{x:.1f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"


def plot(rows: list[dict], backends: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for backend in backends:
        pts = [(r["M"], r[backend]["fb"][0], r[backend]["fwd"][0]) for r in rows if backend in r]
        if not pts:
            continue
        m, fb, fwd = zip(*pts)
        line = ax.plot(m, fb, "o-", label=f"{backend} fwd+bwd")[0]
        ax.plot(m, fwd, "s--", color=line.get_color(), alpha=0.6, label=f"{backend} fwd")
    cpu = [(r["M"], r["cpu"]["fb"][0]) for r in rows if "cpu" in r]
    if cpu:  # a guide of slope 1 through the cpu's largest size: time ∝ intersections
        m_big, t_big = cpu[-1]
        ms = [r["M"] for r in rows]
        ax.plot(ms, [t_big * m / m_big for m in ms], ":", color="gray", label="∝ intersections")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("tile-Gaussian intersections")
    ax.set_ylabel("fastest call (ms)")
    ax.set_title("avatarkit rasterizers, one camera")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    PLOT.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(PLOT, dpi=120)


def bound_paragraph(scene: dict, measured_ms: float, stages: dict[str, float]) -> str:
    """How far the cpu backend is from the arithmetic bound at one size, from counted evaluations."""
    M, fwd_evals, bwd_evals, in_box = pixel_evaluations(scene)
    # Flops per Gaussian-pixel evaluation counted in cpu_kernels (an FMA counts two): the
    # forward's σ, the exp polynomial with its range reduction, alpha, T, the masks and
    # selects and 2 per channel; the backward recomputes all that, divides once, and adds
    # the 9 gradient sums (centre, conic, opacity, 3 colours) and the U, T updates.
    fwd_flops, bwd_flops, peak = 60, 98, 98e9
    bound_ms = (fwd_evals * fwd_flops + bwd_evals * bwd_flops) / peak * 1e3
    kernels_ms = stages["pixel_fwd"] + stages["pixel_bwd"]
    proj_ms = stages["projection_fwd"] + stages["projection_bwd"]
    serial_ms = stages["binning"] + stages["gather"]
    n, res = scene["means"].shape[0], scene["width"]
    from avatarkit.numba_runtime.pool import usable_cores

    per_pair = [stages[k] * 1e6 * usable_cores() / n for k in ("projection_fwd", "projection_bwd")]  # core-ns
    return (
        f"**Distance from the physical bound at ({n // 1000}k, {res}²).** The pixel kernels evaluate "
        f"{fwd_evals / 1e6:.2f} M Gaussian-pixel pairs forward and {bwd_evals / 1e6:.2f} M backward "
        f"({M} tile intersections; the rows of each 8-pixel tile half that a screen box touches, of which "
        f"{in_box / 1e6:.2f} M pixels lie inside the boxes), at about {fwd_flops} and {bwd_flops} flops each. At "
        f"the ~98 GFLOP/s that two cores sustain in a float32 matrix product that is {bound_ms:.1f} ms; the "
        f"measured forward+backward is {measured_ms:.1f} ms, {measured_ms / bound_ms:.1f}× the bound. The pixel "
        f"kernels themselves take {kernels_ms:.1f} ms ({kernels_ms / bound_ms:.1f}× their share of the bound): "
        "a Gaussian's pass over a tile half is one 8-float vector per row, and besides its flops each "
        "evaluation loads and stores the pixel's state (transmittance, depth rank, colour sums; U in the "
        "backward) and recomputes the exponential in the backward. The rest is outside the pixel loops: the projection, "
        f"{proj_ms:.1f} ms forward and backward, is scalar float64 code, about {per_pair[0]:.0f} ns of a core per Gaussian forward "
        f"and {per_pair[1]:.0f} ns backward, bound by the latency of its divisions, square roots and logarithm rather than by "
        f"arithmetic; binning (depth sort and counting sort) and the per-Gaussian gather of the backward, "
        f"{serial_ms:.1f} ms, run on one thread; and about {stages['glue']:.1f} ms is the call itself (two "
        "autograd functions, tensor/array conversions, waking the second thread, the benchmark's loss)."
    )


#: Issue 4's targets, forward+backward on this two-core machine: (backend, N, res) -> ms.
TARGETS_MS = {("cpu", 10_000, 128): 10, ("cpu", 50_000, 256): 40, ("cpu", 100_000, 512): 100, ("torch", 10_000, 128): 250}


def targets(rows: list[dict]) -> list[str]:
    """One line comparing the measured fastest calls (and cpu peak memory) with the targets."""
    parts = []
    for (backend, n, res), limit in TARGETS_MS.items():
        row = next((r for r in rows if (r["n"], r["res"]) == (n, res) and backend in r), None)
        if row is not None:
            got = row[backend]["fb"][0]
            parts.append(f"{backend} ({n // 1000}k, {res}²) {got:.1f} ms vs ≤ {limit} ms {'met' if got <= limit else 'missed'}")
    big = next((r for r in rows if (r["n"], r["res"]) == (100_000, 512) and "cpu" in r), None)
    if big is not None and big["cpu"]["mem"] is not None:
        parts.append(f"cpu peak at (100k, 512²) {big['cpu']['mem']:.0f} MB vs ≤ 100 MB {'met' if big['cpu']['mem'] <= 100 else 'missed'}")
    return [f"- Targets (fastest call): {'; '.join(parts)}."] if parts else []


def section(rows: list[dict], notes: list[str], backends: list[str], repeats: int, device: str, loads: tuple) -> str:
    import numba

    from avatarkit.numba_runtime.pool import usable_cores

    lines = [
        "## Rasterizer",
        "",
        f"`python benchmarks/bench_rasterizer.py` on {platform.machine()}, {os.cpu_count()} CPU cores, "
        f"{torch.get_num_threads()} torch threads, {usable_cores()} cpu-backend threads, torch {torch.__version__}, "
        f"numba {numba.__version__}, device {device}, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')} "
        f"({'set by `import avatarkit`' if STARTING_POLICY is None else 'from the environment'}, before torch loaded). "
        "Scene: `benchmarks/rasterizer_scenes.py` (N Gaussians on a "
        "body-sized ellipsoid, one camera, body ≈80 % of the image height, scales ∝ N^-1/2), RGB, float32. "
        f"Fastest of {repeats} calls (median in brackets) in ms; `torch` gets a third of the repeats, `naive` 3. "
        "Forward is inference under `no_grad`; forward+backward adds `backward()` of a random-weighted sum of "
        "image and alpha with gradients to means, quats, scales, opacities and colors. Peak = resident memory "
        "above the level before one forward+backward (numba's allocations included). `naive` is the peer "
        "written in the benchmark: each tile's list padded to the longest one, autograd through "
        "[tiles × longest list × 256] tensors. ×naive = naive time / backend time, forward+backward. "
        f"Load average (1/5/15 min) before the run {loads[0]}, after {loads[1]}: other jobs shared the two "
        "cores, so medians wander; fastest calls are the steadier figure.",
        "",
        "| N | image | intersections | backend | forward (ms) | fwd+bwd (ms) | peak (MB) | ×naive |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        for backend in backends:
            if backend not in r:
                continue
            b = r[backend]
            ratio = f"{r['naive']['fb'][0] / b['fb'][0]:.1f}" if "naive" in r else "–"
            mem = "–" if b["mem"] is None else f"{b['mem']:.0f}"
            lines.append(
                f"| {r['n'] // 1000}k | {r['res']}² | {r['M']} | {backend} | {b['fwd'][0]:.1f} ({b['fwd'][1]:.1f}) | "
                f"{b['fb'][0]:.1f} ({b['fb'][1]:.1f}) | {mem} | {ratio} |"
            )
    lines += [""] + [note if note.startswith("- ") else f"- {note}." for note in notes]
    lines += targets(rows)
    if "stages" in rows[0]:
        lines += ["", *stage_table(rows)]
    lines += ["", "![scaling](img/rasterizer_scaling.png)", ""]
    return "\n".join(lines) + "\n"


STAGES = [("projection_fwd", "projection fwd"), ("binning", "binning"), ("pixel_fwd", "pixels fwd"),
          ("pixel_bwd", "pixels bwd"), ("gather", "gather"), ("projection_bwd", "projection bwd"),
          ("glue", "rest"), ("fwd+bwd", "fwd+bwd")]  # fmt: skip


def stage_table(rows: list[dict]) -> list[str]:
    """Where the cpu backend's forward+backward goes, stage by stage (fastest call of each, ms)."""
    head = "| N | image | " + " | ".join(name for _, name in STAGES) + " |"
    out = [
        "Where the cpu backend's time goes (`python benchmarks/bench_rasterizer_profile.py`, same threads; each "
        "stage timed alone, fastest call in ms; *rest* = the whole call minus the stages: autograd, tensor/array "
        "conversions, the loss and its backward, waking the worker thread; it comes out negative where the load "
        "on the cores changed between the separate measurements):",
        "",
        head,
        "|" + "---|" * (len(STAGES) + 2),
    ]
    for r in rows:
        st = r["stages"]
        out.append(f"| {r['n'] // 1000}k | {r['res']}² | " + " | ".join(f"{st[k]:.1f}" for k, _ in STAGES) + " |")
    return out


def write_section(text: str) -> None:
    """Replaces (or appends) this benchmark's section, leaving the rest of the file alone."""
    doc = DOC.read_text() if DOC.exists() else "# Benchmarks\n"
    pattern = re.compile(r"^## Rasterizer\n.*?(?=^## |\Z)", re.S | re.M)
    doc = pattern.sub(lambda _: text + "\n", doc) if pattern.search(doc) else doc.rstrip("\n") + "\n\n" + text
    DOC.parent.mkdir(parents=True, exist_ok=True)
    DOC.write_text(doc)


def other_policy_rows(policy: str, sizes, repeats: int) -> list[dict]:
    """The cpu backend's rows from this script rerun in a child with another OpenMP wait policy."""
    out = Path(tempfile.mkdtemp()) / "rows.json"
    cmd = [sys.executable, __file__, "--backends", "cpu", "--no-write", "--repeats", str(repeats), "--json", str(out),
           "--sizes", *[f"{n}x{r}" for n, r in sizes]]  # fmt: skip
    subprocess.run(cmd, env=dict(os.environ, OMP_WAIT_POLICY=policy), check=True, stdout=subprocess.DEVNULL)
    rows = json.loads(out.read_text())
    shutil.rmtree(out.parent)
    return rows


def policy_line(policy: str, rows: list[dict]) -> str:
    cells = ", ".join(f"{r['n'] // 1000}k: {r['cpu']['fwd'][0]:.1f} / {r['cpu']['fb'][0]:.1f} ms" for r in rows)
    return (f"- cpu backend with OMP_WAIT_POLICY={policy} instead (forward / forward+backward, fastest call, "
            f"same command in a child process, run first): {cells}. The cpu kernels run on avatarkit's own "
            "threads, not OpenMP's, so the policy only reaches the few PyTorch ops around them.")


THREADS_NOTE = (
    "- Threads: the cpu backend's kernels are plain `nogil` numba functions that "
    "`avatarkit/numba_runtime/pool.py` runs on the calling thread and one pool thread per further core; the "
    "copies take work items (tiles heaviest first, chunks of Gaussians) from a shared atomic counter. Unlike "
    "numba's OpenMP layer this loads no second OpenMP runtime beside PyTorch's, whose spinning workers fought "
    "numba's over the two cores, and ends in no barrier that waits for a worker the system has not scheduled yet; "
    "unlike its workqueue layer it can be entered from several Python threads at once "
    "(`tests/rasterizers/test_rasterizer_cpu_kernels.py`). Results do not depend on the number of threads."
)

#: The default demo's training step before the cpu backend's projection moved into numba
#: (commit da16a29, same command, cpu backend, OMP_WAIT_POLICY=PASSIVE, load average 0.8).
TRAIN_STEP_BEFORE_MS = 63.3


def train_step_ms(steps: int, policy: str | None) -> float:
    """The default demo's training step with the cpu backend, in a child process.

    Args:
        steps: timed steps.
        policy: OMP_WAIT_POLICY for the child; None keeps avatarkit's default, "" gives
            libgomp its own default (spin a while, then sleep; libgomp warns about the value).
    """
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_train_step.py"), "--steps", str(steps), "--backends", "cpu"]
    env = dict(os.environ)
    env.pop("OMP_WAIT_POLICY", None)
    if policy is not None:
        env["OMP_WAIT_POLICY"] = policy
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
    row = next(line for line in out.splitlines() if line.startswith("| cpu |"))
    return float(row.split("|")[2])


def train_step_line(steps: int) -> str:
    """The demo's training step now, before the rework, and with OpenMP's own waiting."""
    passive, spinning = train_step_ms(steps, None), train_step_ms(steps, "")
    return (f"- Default demo training step (`python benchmarks/bench_train_step.py --steps {steps} --backends cpu`, "
            f"GaussianAvatars on the synthetic head, in a child process): {passive:.1f} ms per step, against "
            f"{TRAIN_STEP_BEFORE_MS} ms at commit da16a29 before the projection moved into the cpu kernels. "
            f"With libgomp's default waiting instead of the PASSIVE that `import avatarkit` sets "
            f"(`OMP_WAIT_POLICY=`, same command): {spinning:.1f} ms per step — PyTorch's OpenMP workers spin "
            "after every op and take the cores that the main thread and the other processes need.")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backends", nargs="+", default=["cpu", "torch", "naive"])
    parser.add_argument("--sizes", nargs="+", default=[f"{n}x{r}" for n, r in SIZES], help="N x resolution, e.g. 10000x128")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-write", action="store_true", help="print only, leave docs alone")
    parser.add_argument("--json", type=Path, help="also dump the measured rows here")
    parser.add_argument("--compare-policy", default="ACTIVE", help="OpenMP wait policy of the cpu rerun ('' to skip)")
    parser.add_argument("--train-steps", type=int, default=100, help="time the demo's training step too (0: skip)")
    parser.add_argument("--forward-only", action="store_true",
                        help="time inference renders only and print frames per second (docs left alone)")  # fmt: skip
    parser.add_argument("--width", type=int, help="with --forward-only: image width, the resolution being the height")
    args = parser.parse_args()
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes]
    if args.width is not None and not args.forward_only:
        parser.error("--width needs --forward-only")
    if args.forward_only:
        rows = forward_rates(args.backends, sizes, args.width, args.repeats, args.device)
        if args.json:
            args.json.write_text(json.dumps(rows))
        return
    before = load_average()
    extra = []
    if not args.no_write and args.compare_policy and "cpu" in args.backends:
        extra = [policy_line(args.compare_policy, other_policy_rows(args.compare_policy, sizes, args.repeats))]
    rows, notes = run(args.backends, sizes, args.repeats, args.device)
    if "cpu" in args.backends and args.device == "cpu":
        extra.append(THREADS_NOTE)
    if args.train_steps and args.device == "cpu" and "cpu" in args.backends and not args.no_write:
        extra.append(train_step_line(args.train_steps))
    if args.json:
        args.json.write_text(json.dumps(rows))
    loads = (before, load_average())
    text = section(rows, notes + extra, args.backends, args.repeats, args.device, loads)
    bound_at = next((r for r in rows if (r["n"], r["res"]) == (10_000, 128) and "stages" in r), None)
    if bound_at is not None:
        para = bound_paragraph(avatar_scene(10_000, 128), bound_at["cpu"]["fb"][0], bound_at["stages"])
        text = text.rstrip("\n") + "\n\n" + para + "\n"
    print(text)
    for note in notes:
        print(note)
    if not args.no_write:
        plot(rows, args.backends)
        write_section(text)
        print(f"wrote the '## Rasterizer' section of {DOC} and {PLOT}")


if __name__ == "__main__":
    main()
