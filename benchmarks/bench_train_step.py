"""Training-step time of the default GaussianAvatars run on the synthetic head, per backend.

Runs the same steps (same seed, same frames) with each rasterizer backend in one process
and prints a Markdown table: milliseconds per step and the ratio against the `torch` peer.

    python benchmarks/bench_train_step.py [--steps 200] [--backends torch cpu]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from builders import compose_run  # noqa: E402

from avatarkit.engine.trainer import Trainer  # noqa: E402


def time_backend(backend: str, steps: int) -> tuple[float, int]:
    cfg = compose_run(["method=gaussianavatars", f"rasterizer={backend}", "train.preview_every=0"])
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
    parser.add_argument("--backends", nargs="+", default=["torch", "cpu"])
    args = parser.parse_args()
    rows = {b: time_backend(b, args.steps) for b in args.backends}
    peer = rows.get("torch", next(iter(rows.values())))[0]
    print(f"| backend | ms / step (first {args.steps} steps after 5 warm-up) | Gaussians at the end | vs torch |")
    print("|---|---|---|---|")
    for backend, (ms, n) in rows.items():
        print(f"| {backend} | {ms:.1f} | {n} | {peer / ms:.1f}× |")


if __name__ == "__main__":
    main()
