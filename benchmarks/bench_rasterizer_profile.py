"""Where the ``cpu`` rasterizer's time goes: each stage of one forward+backward, timed alone.

    python benchmarks/bench_rasterizer_profile.py [--sizes 10000x128 100000x512] [--threads 1 2]
    python benchmarks/bench_rasterizer_profile.py --threads 1 --cpu-time   # on a busy machine

Stages: the projection kernel (forward, backward), binning (sort + counting sort),
the pixel kernels (forward, backward), the per-Gaussian gather, and the whole call
through ``rasterize`` + ``backward()``; "glue" is the whole minus the stages (autograd,
tensor conversions, the loss). Fastest of ``--repeats`` calls in ms.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
import avatarkit  # noqa: E402,F401

import numpy as np  # noqa: E402
import torch  # noqa: E402

from rasterizer_scenes import avatar_scene  # noqa: E402

from avatarkit.rasterizers import RasterInputs, RasterSettings  # noqa: E402
from avatarkit.rasterizers import cpu_backend as cb  # noqa: E402
from avatarkit.rasterizers import cpu_kernels as K  # noqa: E402
from avatarkit.rasterizers.cpu_backend import CpuRasterizer  # noqa: E402

GRAD_KEYS = ("means", "quats", "scales", "opacities", "colors")


#: Clock of ``fastest``: wall time, or with ``--cpu-time`` the calling thread's CPU time,
#: which other processes on the cores do not inflate (meaningful with one thread only).
CLOCK = time.perf_counter


def fastest(fn, repeats: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = CLOCK()
        fn()
        best = min(best, CLOCK() - t0)
    return best * 1e3


def profile(n: int, res: int, threads: int, repeats: int) -> dict[str, float]:
    scene = avatar_scene(n, res)
    raster = CpuRasterizer(CpuRasterizer.Config(threads=threads))
    leaves = {k: scene[k].detach().clone().requires_grad_(True) for k in GRAD_KEYS}
    args = dict(scene, **leaves)
    colors, alphas, meta = raster(RasterInputs(**args), RasterSettings()).as_gsplat()
    w_c, w_a = torch.rand(colors.shape), torch.rand(alphas.shape)

    def whole():
        c, a, _ = raster(RasterInputs(**args), RasterSettings()).as_gsplat()
        ((c * w_c).sum() + (a * w_a).sum()).backward()

    def forward_only():
        with torch.no_grad():
            raster(RasterInputs(**scene), RasterSettings())

    # Capture one call's autograd state to run the stages alone.
    c, a, meta = raster(RasterInputs(**args), RasterSettings()).as_gsplat()
    pixel_node = c.grad_fn
    while type(pixel_node).__name__ != "PixelStageBackward":
        pixel_node = pixel_node.next_functions[0][0]
    pctx = pixel_node
    proj_node = meta["means2d"].grad_fn
    setup = proj_node.setup
    plan = pctx.plan
    g_color, g_alpha = w_c.numpy(), w_a[..., 0].numpy()

    def projection_forward():
        proj_node_inputs = (setup, *[args.get(k) for k in ("means", "quats", "scales")], None, args["opacities"],
                            args["colors"][None], args["viewmats"], args["Ks"], None)  # fmt: skip
        with torch.no_grad():
            cb.Project.apply(*proj_node_inputs)

    def binning():
        cb.bin_projected(setup, 1, n)

    def pixel_forward():
        cb.forward_kernels(pctx.pack, pctx.bg, plan)

    buf = np.empty((plan.flat_ids.size, 6 + pctx.bg.shape[1]), pctx.pack.dtype)
    work = K.heaviest_first(pctx.deepest)

    def pixel_backward():
        cb.run_workers(K.backward_worker, (work, pctx.pack, plan.offsets, plan.flat_ids, pctx.bg, plan.width,
                                           plan.height, plan.tile_size, plan.tile_width, plan.tile_height, g_color,
                                           g_alpha, pctx.T, pctx.last, buf), threads)  # fmt: skip

    G, D = pctx.pack.shape[0], pctx.bg.shape[1]
    outs = (np.empty((G, 2), buf.dtype), np.empty((G, 3), buf.dtype), np.empty(G, buf.dtype), np.empty((G, D), buf.dtype))

    def gather():
        K.gather_grads(buf, plan.flat_ids, *outs)

    gm, gcn, go, gf = (torch.rand(n, 2)[None], torch.rand(n, 3)[None], torch.rand(n)[None], torch.rand(n, D)[None])

    def projection_backward():
        proj_node.apply(gm, torch.zeros(1, n), gcn, go, gf, None, None)

    stages = dict(projection_fwd=projection_forward, binning=binning, pixel_fwd=pixel_forward,
                  pixel_bwd=pixel_backward, gather=gather, projection_bwd=projection_backward)  # fmt: skip
    out = {name: fastest(fn, repeats) for name, fn in stages.items()}
    out["forward"] = fastest(forward_only, repeats)
    out["fwd+bwd"] = fastest(whole, repeats)
    out["glue"] = out["fwd+bwd"] - sum(out[k] for k in stages)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["10000x128", "50000x256", "100000x512"])
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--cpu-time", action="store_true", help="time the calling thread's CPU time (use --threads 1)")
    args = parser.parse_args()
    global CLOCK
    if args.cpu_time:
        CLOCK = time.thread_time
    print(f"load average {os.getloadavg()[0]:.2f}")
    for size in args.sizes:
        n, res = (int(v) for v in size.split("x"))
        for threads in args.threads:
            row = profile(n, res, threads, args.repeats)
            cells = "  ".join(f"{k} {v:.2f}" for k, v in row.items())
            print(f"N={n} {res}² threads={threads}: {cells}", flush=True)
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
