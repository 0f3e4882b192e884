"""The four methods on the default synthetic subjects: quality, training time, size, render speed.

Trains each method with its own config (`avatarkit train method=<m>`, GaussianAvatars on the
synthetic head, the others on the synthetic body), evaluates the novel-view (val) and
novel-pose (test) splits and prints a Markdown table. Extra overrides per method go after
`--set METHOD=OVERRIDE` (repeatable), and are printed under the table.

    python benchmarks/bench_methods.py [--methods gaussianavatars gart hugs gauhuman] \\
        [--set hugs=deformer.init_count=55000] [--out outputs/bench_methods]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

METHODS = ["gaussianavatars", "gart", "hugs", "gauhuman"]


def run(method: str, extra: list[str], out: Path) -> dict:
    """Trains and evaluates one method in fresh processes; returns its results.json."""
    run_dir = out / method
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "avatarkit", "train", f"method={method}", f"hydra.run.dir={run_dir}",
                    "train.preview_every=0", *extra], check=True)  # fmt: skip
    wall = time.perf_counter() - start
    subprocess.run([sys.executable, "-m", "avatarkit", "eval", f"run={run_dir}", "write_images=false"], check=True)
    results = json.loads((run_dir / "results.json").read_text())
    results["wall_s"] = wall
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=METHODS)
    parser.add_argument("--set", action="append", default=[], metavar="METHOD=OVERRIDE")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_methods"))
    args = parser.parse_args()
    extra: dict[str, list[str]] = {}
    for item in args.set:
        method, override = item.split("=", 1)
        extra.setdefault(method, []).append(override)
    rows = []
    for method in args.methods:
        r = run(method, extra.get(method, []), args.out)
        val, test = r["splits"]["val"], r["splits"]["test"]
        rows.append(f"| {method} | {r['subject']} | {val['psnr']:.2f} / {val['ssim']:.4f} | {test['psnr']:.2f} / "
                    f"{test['ssim']:.4f} | {r['wall_s'] / 60:.1f} | {r['num_gaussians']} | {test['render_fps']:.0f} |")  # fmt: skip
        (args.out / "table.md").write_text("\n".join(rows) + "\n")
    print("| method | subject | novel view PSNR / SSIM | novel pose PSNR / SSIM | train min | Gaussians | render FPS |")
    print("|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    for method, overrides in extra.items():
        print(f"\n{method}: {' '.join(overrides)}")


if __name__ == "__main__":
    main()
