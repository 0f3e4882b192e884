"""The photometric training loss (L1 + D-SSIM), forward and backward, at the methods' image sizes.

Times :func:`avatarkit.engine.losses.photometric` with its default weights on float32
images with ``requires_grad`` on the prediction: forward, then ``backward()`` of the
sum of its terms. Each path is timed in the same process, alternating rounds, as the
median of ``--repeats`` calls per round (the best round's median is reported):

- ``pytorch``: L1 in PyTorch ops and the SSIM of five moment images filtered by banded
  blur matrices (``losses.ssim_torch``), with autograd: what ``photometric`` runs
  where the kernels do not apply (``losses._fused`` false);
- ``kernel``: what ``photometric`` runs on float32 CPU images, L1 and SSIM fused in the
  numba kernels of ``avatarkit.engine.ssim_kernel``.

The synthetic subjects train at 128² (``conf/synth.yaml``; GART crops to the mask's box).

    python benchmarks/bench_loss.py [--sizes 128 256 512] [--repeats 50] [--rounds 3]
"""

from __future__ import annotations

import argparse
import statistics
import time
from unittest import mock

import avatarkit  # noqa: F401  (OpenMP settings before torch, as in training)
import torch

from avatarkit.engine import losses


def step(cfg: losses.LossConfig, pred: torch.Tensor, gt: torch.Tensor) -> None:
    pred.grad = None
    sum(losses.photometric(cfg, pred, gt).values()).backward()


def median_ms(cfg: losses.LossConfig, pred: torch.Tensor, gt: torch.Tensor, repeats: int) -> float:
    step(cfg, pred, gt)  # first call: compilation, blur matrices
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step(cfg, pred, gt)
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[128, 256, 512])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    cfg = losses.LossConfig()
    paths = {"pytorch": lambda *args: False, "kernel": losses._fused}
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; L1 {cfg.l1} + D-SSIM {cfg.ssim}, float32")
    columns = [f"{p} fwd+bwd (ms)" for p in paths] + ["pytorch / kernel"]
    print("| size | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for size in args.sizes:
        gen = torch.Generator().manual_seed(size)
        gt = torch.rand(size, size, 3, generator=gen)
        pred = (gt + 0.1 * torch.randn(size, size, 3, generator=gen)).clamp(0, 1).requires_grad_()
        best = {p: float("inf") for p in paths}
        for _ in range(args.rounds):
            for name, fn in paths.items():
                with mock.patch.object(losses, "_fused", fn):
                    best[name] = min(best[name], median_ms(cfg, pred, gt, args.repeats))
        cells = [f"{best[p]:.2f}" for p in paths] + [f"{best['pytorch'] / best['kernel']:.2f}×"]
        print(f"| {size}² | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
