"""The optimiser step and the finite checks of a training step, old path against new, in one process.

Adam: ``torch.optim.Adam`` as the trainer built it before (per-op, one group per
parameter) against :func:`avatarkit.gaussians.fused_adam`. Finite checks: one
``isfinite().all()`` and host sync per tensor (before) against
``Trainer._check_finite`` (one sum per tensor, one sync). Tensors of a 3DGS set of
``--n`` Gaussians at SH degree 3; medians of ``--repeats`` calls, alternating rounds.

    python benchmarks/bench_optimiser_step.py [--n 30000] [--repeats 30] [--rounds 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from types import SimpleNamespace

import avatarkit  # noqa: F401  (OpenMP settings before torch, as in training)
import torch

from avatarkit.engine.trainer import Trainer
from avatarkit.gaussians import fused_adam

SHAPES = {"means": (3,), "quats": (4,), "scales": (3,), "opacities": (1,), "sh_dc": (1, 3), "sh_rest": (15, 3)}


def per_tensor_check(tensors: dict[str, torch.Tensor]) -> None:
    for t in tensors.values():
        if not bool(torch.isfinite(t).all()):
            raise RuntimeError("non-finite")


def median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=30000)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    torch.manual_seed(0)
    tensors = {k: torch.randn(args.n, *s) for k, s in SHAPES.items()}

    def adam(make):
        params = [torch.nn.Parameter(t.clone()) for t in tensors.values()]
        opt = make([{"params": [p], "lr": 1e-3} for p in params])
        for p in params:
            p.grad = torch.randn_like(p)
        return opt.step

    variants = {
        "Adam, per-op (before)": adam(lambda groups: torch.optim.Adam(groups, lr=0.0, eps=1e-15)),
        "Adam, fused_adam": adam(lambda groups: fused_adam(groups, eps=1e-15)),
        "finite check, per tensor (before)": lambda: per_tensor_check(tensors),
        "finite check, Trainer._check_finite": lambda: Trainer._check_finite(SimpleNamespace(step=0), "x", tensors),
    }
    results: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(args.rounds):
        for name, fn in variants.items():
            fn()  # warm
            results[name].append(median_ms(fn, args.repeats))
    print(f"{args.n} Gaussians, torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"load average {os.getloadavg()[0]:.1f}; median ms of {args.repeats} calls, range over {args.rounds} rounds\n")
    print("| step | ms |\n|---|---|")
    for name, ms in results.items():
        print(f"| {name} | {min(ms):.2f}–{max(ms):.2f} |")


if __name__ == "__main__":
    main()
