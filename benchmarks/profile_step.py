"""Where a method's training step spends its time, by PyTorch op: a Markdown table.

Builds the method's default run (as ``avatarkit train method=M``), trains a few warm-up
steps, then runs ``--steps`` steps under ``torch.profiler`` and prints, per step: the wall
time, the ops with the most self time (with their input shapes), and
three groups: the dense matrix products (``mm``, ``addmm``, ``bmm``, with the rate they
ran at, from the profiler's FLOP count), the cpu rasterizer's autograd functions and the
fused loss kernel. The stage profile of ``bench_methods_speed.py`` says which stage is
slow; this says which ops inside it are, and whether a stage is bound by arithmetic
that a kernel cannot remove.

    python benchmarks/profile_step.py --method hugs [--steps 5] [--warmup 3] [--top 12]
        [--set OVERRIDE] [--out FILE.md]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import avatarkit  # noqa: E402,F401  (before torch: its OpenMP settings apply)
import torch  # noqa: E402
from builders import compose_run  # noqa: E402

from avatarkit.engine.trainer import Trainer  # noqa: E402

MATMUL = ("aten::mm", "aten::addmm", "aten::bmm")
RASTERIZER = ("Project", "PixelStage", "ProjectBackward", "PixelStageBackward")
LOSS_KERNEL = ("FusedL1SSIM", "FusedL1SSIMBackward")


def profile(overrides: list[str], steps: int, warmup: int) -> tuple[float, int, list]:
    """Per-step wall ms, the Gaussian count and the profiler's per-(op, shapes) averages."""
    cfg = compose_run([*overrides, "train.preview_every=0"])
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, Path(tmp))
        for _ in range(warmup):
            trainer.train_step()
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], record_shapes=True,
                                    with_flops=True) as prof:  # fmt: skip
            start = time.perf_counter()
            for _ in range(steps):
                trainer.train_step()
            wall = (time.perf_counter() - start) * 1e3 / steps
        return wall, len(trainer.avatar.gaussians), prof.key_averages(group_by_input_shape=True)


def table(method: str, overrides: list[str], steps: int, wall: float, count: int, events: list, top: int) -> str:
    """The Markdown report of one profile."""
    per_step = lambda us: us / 1e3 / steps  # noqa: E731  (profiler µs over all steps → ms a step)
    rows = sorted(events, key=lambda e: e.self_cpu_time_total, reverse=True)
    lines = [
        f"`python benchmarks/profile_step.py --method {method}"
        + "".join(f" --set {o}" for o in overrides) + f"`: {count} Gaussians, {wall:.1f} ms a step "
        f"(wall, profiler on, mean of {steps})",
        "",
        "| op | input shapes | calls / step | self ms / step | share of the step |",
        "|---|---|---|---|---|",
    ]  # fmt: skip
    for e in rows[:top]:
        shapes = ", ".join(str(s) for s in e.input_shapes if s)
        ms = per_step(e.self_cpu_time_total)
        lines.append(f"| `{e.key}` | {shapes} | {e.count / steps:g} | {ms:.1f} | {ms / wall:.0%} |")
    groups: dict[str, float] = defaultdict(float)
    flops = 0.0
    for e in events:
        for name, keys in (("matmul", MATMUL), ("raster", RASTERIZER), ("loss", LOSS_KERNEL)):
            if e.key in keys:
                groups[name] += per_step(e.self_cpu_time_total)
        if e.key in MATMUL:
            flops += e.flops / steps
    rate = flops / (groups["matmul"] * 1e-3) / 1e9 if groups["matmul"] else 0.0
    lines += [
        "",
        f"- dense matrix products (`mm`, `addmm`, `bmm`): {groups['matmul']:.1f} ms a step "
        f"({groups['matmul'] / wall:.0%}), {flops / 1e9:.3g} GFLOP at {rate:.3g} GFLOP/s",
        f"- the cpu rasterizer (forward and backward): {groups['raster']:.1f} ms ({groups['raster'] / wall:.0%})",
        f"- the fused L1 + SSIM loss (forward and backward): {groups['loss']:.1f} ms ({groups['loss'] / wall:.0%})",
    ]  # fmt: skip
    return "\n".join(lines) + "\n"


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", default="gaussianavatars")
    parser.add_argument("--steps", type=int, default=5, help="profiled steps")
    parser.add_argument("--warmup", type=int, default=3, help="steps before profiling (kernels load, caches fill)")
    parser.add_argument("--top", type=int, default=12, help="ops listed, by self time")
    parser.add_argument("--set", action="append", default=[], metavar="OVERRIDE", help="an extra Hydra override")
    parser.add_argument("--out", type=Path, help="also write the table to this Markdown file")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.warmup < 0 or args.top < 1:
        parser.error("--steps and --top must be at least 1, --warmup at least 0")
    return args


def main() -> None:
    args = parse()
    overrides = [f"method={args.method}", *args.set]
    wall, count, events = profile(overrides, args.steps, args.warmup)
    text = table(args.method, args.set, args.steps, wall, count, events, args.top)
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
