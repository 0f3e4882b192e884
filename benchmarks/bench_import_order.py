"""The cpu rasterizer's speed whether avatarkit or torch is imported first.

``import avatarkit`` sets OpenMP's waiting policy for PyTorch's workers, which only takes
effect when torch is not loaded yet. Scripts and notebooks usually import torch first.
This runs the same forward+backward in child processes of both orders, alternating
rounds so that both see the same machine load, and prints the medians side by side.

    python benchmarks/bench_import_order.py [--sizes 10000x128 50000x256 100000x512] [--repeats 15] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

CHILD = r"""
import json, sys, time
order, sizes, repeats = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3])
if order == "torch-first":
    import torch
    import avatarkit
else:
    import avatarkit
    import torch
from avatarkit.rasterizers import rasterize
sys.path.insert(0, sys.argv[4])
from rasterizer_scenes import avatar_scene

out = {}
for n, res in sizes:
    scene = avatar_scene(n, res)
    means = scene["means"].requires_grad_()
    def step():
        render, alpha, _ = rasterize(**{**scene, "means": means}, backend="cpu")
        (render.sum() + alpha.sum()).backward()
    for _ in range(3):
        step()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    times.sort()
    out[f"{n}x{res}"] = {"median_ms": 1e3 * times[len(times) // 2], "min_ms": 1e3 * times[0]}
print(json.dumps(out))
"""

ORDERS = ("avatarkit-first", "torch-first")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["10000x128", "50000x256", "100000x512"])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    sizes = [[int(v) for v in s.split("x")] for s in args.sizes]
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    here = str(Path(__file__).resolve().parent)
    results: dict[str, list[dict]] = {o: [] for o in ORDERS}
    for _ in range(args.rounds):
        for order in ORDERS:
            done = subprocess.run([sys.executable, "-c", CHILD, order, json.dumps(sizes), str(args.repeats), here],
                                  env=env, check=True, capture_output=True, text=True)  # fmt: skip
            results[order].append(json.loads(done.stdout.strip().splitlines()[-1]))
    print(f"load average {os.getloadavg()[0]:.1f}; medians of {args.repeats} fwd+bwd per round, {args.rounds} rounds\n")
    print("| size | avatarkit first (ms) | torch first (ms) | torch first / avatarkit first |")
    print("|---|---|---|---|")
    for size in args.sizes:
        a = sorted(r[size]["median_ms"] for r in results["avatarkit-first"])
        t = sorted(r[size]["median_ms"] for r in results["torch-first"])
        ratio = t[len(t) // 2] / a[len(a) // 2]
        print(f"| ({size.replace('x', ', ')}²) | {a[0]:.1f}–{a[-1]:.1f} | {t[0]:.1f}–{t[-1]:.1f} | {ratio:.2f} |")


if __name__ == "__main__":
    main()
