"""Training-step time of a method's default run, per rasterizer backend (and, for the LBS
methods, with and without reusing the forward's skinning weights in the weight loss).

Runs the same steps (same seed, same frames) for each variant in one process and prints a
Markdown table: milliseconds per step and the ratio against the first row, the peer.

    python benchmarks/bench_train_step.py [--steps 200] [--backends torch cpu]
    python benchmarks/bench_train_step.py --method hugs --set deformer.init_count=0 \\
        --backends cpu --weight-reuse-peer
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from builders import compose_run  # noqa: E402

from avatarkit.deformers.lbs import LBS  # noqa: E402
from avatarkit.engine.trainer import Trainer  # noqa: E402


@contextmanager
def without_weight_reuse():
    """Every ``LBS.weights`` call decodes again, as before the reuse (the peer)."""
    kept = LBS.weights
    LBS.weights = lambda self, x: self.weight_source(x)
    try:
        yield
    finally:
        LBS.weights = kept


def time_steps(overrides: list[str], steps: int) -> tuple[float, int]:
    cfg = compose_run([*overrides, "train.preview_every=0"])
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, Path(tmp))
        for _ in range(5):  # JIT and caches warm
            trainer.train_step()
        start = time.perf_counter()
        for _ in range(steps):
            trainer.train_step()
        return (time.perf_counter() - start) / steps * 1000, len(trainer.avatar.gaussians)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--method", default="gaussianavatars")
    parser.add_argument("--set", action="append", default=[], metavar="OVERRIDE", help="an extra Hydra override")
    parser.add_argument("--backends", nargs="+", default=["torch", "cpu"])
    parser.add_argument("--weight-reuse-peer", action="store_true",
                        help="first time each backend with the weights decoded twice a step")  # fmt: skip
    args = parser.parse_args()
    rows = {}
    for backend in args.backends:
        overrides = [f"method={args.method}", f"rasterizer={backend}", *args.set]
        if args.weight_reuse_peer:
            with without_weight_reuse():
                rows[f"{backend}, weights decoded twice"] = time_steps(overrides, args.steps)
        rows[backend] = time_steps(overrides, args.steps)
    peer_name, (peer, _) = next(iter(rows.items()))
    print(f"`{args.method}` {' '.join(args.set)}\n")
    print(f"| variant | ms / step (first {args.steps} steps after 5 warm-up) | Gaussians at the end | vs {peer_name} |")
    print("|---|---|---|---|")
    for name, (ms, n) in rows.items():
        print(f"| {name} | {ms:.1f} | {n} | {peer / ms:.2f}× |")


if __name__ == "__main__":
    main()
