"""The four methods on the synthetic subjects: quality, where the error lies, training time, size.

Trains each method with its own config (`avatarkit train method=<m>`, GaussianAvatars on the
synthetic head, the others on the synthetic body), evaluates the novel-view (val) and
novel-pose (test) splits and prints a Markdown table. `--subjects` adds runs on other
subjects (`synth_body_sparse`: four training cameras; `default` is each method's own),
`--own-length` trains each method for its official run length instead of the subject
preset's 3000 steps. For every run the novel-view squared error is split into the
one-pixel silhouette band of the ground-truth mask, the interior and the background.
Extra overrides per method go after `--set METHOD=OVERRIDE` (repeatable) and are printed
under the table.

    python benchmarks/bench_methods.py [--methods gaussianavatars gart hugs gauhuman] \\
        [--subjects default synth_body_sparse] [--own-length] [--set hugs=deformer.init_count=55000] \\
        [--out outputs/bench_methods]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

METHODS = ["gaussianavatars", "gart", "hugs", "gauhuman"]
HEAD_METHODS = {"gaussianavatars"}


def run(method: str, subject: str, extra: list[str], out: Path) -> dict:
    """Trains and evaluates one method on one subject in fresh processes; returns its results.json."""
    run_dir = out / f"{method}-{subject}"
    data = [] if subject == "default" else [f"data={subject}"]
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "avatarkit", "train", f"method={method}", *data, f"hydra.run.dir={run_dir}",
                    "train.preview_every=0", *extra], check=True)  # fmt: skip
    wall = time.perf_counter() - start
    subprocess.run([sys.executable, "-m", "avatarkit", "eval", f"run={run_dir}"], check=True)
    results = json.loads((run_dir / "results.json").read_text())
    results["wall_s"] = wall
    results["error_split"] = error_split(run_dir / "predictions" / "val")
    return results


def silhouette_band(mask: np.ndarray) -> np.ndarray:
    """Pixels within one pixel of the mask's outline: its 3×3 dilation minus its 3×3 erosion. [H, W] bool"""
    inside = (mask > 0.5).astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    return cv2.dilate(inside, kernel) != cv2.erode(inside, kernel)


def error_split(pred_dir: Path) -> dict[str, float]:
    """Shares of the summed squared error over a split's predictions: band, interior, background.

    Args:
        pred_dir: ``predictions/<split>`` of a run, with ``color/``, ``gt-color/`` and ``mask/``.
    """
    sums = {"band": 0.0, "interior": 0.0, "background": 0.0}
    pixels = {k: 0 for k in sums}
    for path in sorted((pred_dir / "color").glob("*.png")):
        pred = cv2.imread(str(path), cv2.IMREAD_COLOR).astype(np.float64) / 255
        gt = cv2.imread(str(pred_dir / "gt-color" / path.name), cv2.IMREAD_COLOR).astype(np.float64) / 255
        mask = cv2.imread(str(pred_dir / "mask" / path.name), cv2.IMREAD_GRAYSCALE).astype(np.float64) / 255
        sq = ((pred - gt) ** 2).sum(-1)  # [H, W]
        band = silhouette_band(mask)
        regions = {"band": band, "interior": ~band & (mask > 0.5), "background": ~band & (mask <= 0.5)}
        for name, where in regions.items():
            sums[name] += float(sq[where].sum())
            pixels[name] += int(where.sum())
    total = sum(sums.values()) or 1.0
    return {**{f"{k}_share": v / total for k, v in sums.items()}, **{f"{k}_pixels": v for k, v in pixels.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=METHODS)
    parser.add_argument("--subjects", nargs="+", default=["default"],
                        help="'default' (each method's own subject) and/or data presets, e.g. synth_body_sparse")  # fmt: skip
    parser.add_argument("--own-length", action="store_true", help="train.iterations=null: the method's official length")
    parser.add_argument("--set", action="append", default=[], metavar="METHOD=OVERRIDE")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_methods"))
    args = parser.parse_args()
    extra: dict[str, list[str]] = {}
    for item in args.set:
        method, override = item.split("=", 1)
        extra.setdefault(method, []).append(override)
    length = ["train.iterations=null"] if args.own_length else []
    rows = []
    for subject in args.subjects:
        for method in args.methods:
            if subject.startswith("synth_body") and method in HEAD_METHODS:
                continue  # a head method on the body subjects is not part of the table
            r = run(method, subject, length + extra.get(method, []), args.out)
            val, test, e = r["splits"]["val"], r["splits"]["test"], r["error_split"]
            rows.append(f"| {method} | {r['subject']} | {r['checkpoint_step']} | {val['psnr']:.2f} / {val['ssim']:.4f} | "
                        f"{test['psnr']:.2f} / {test['ssim']:.4f} | {e['band_share']:.0%} / {e['interior_share']:.0%} / "
                        f"{e['background_share']:.0%} | {r['wall_s'] / 60:.1f} | {r['num_gaussians']} |")  # fmt: skip
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / "table.md").write_text("\n".join(rows) + "\n")
    print("| method | subject | steps | novel view PSNR / SSIM | novel pose PSNR / SSIM | "
          "novel-view error: band / interior / background | train min | Gaussians |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    for method, overrides in extra.items():
        print(f"\n{method}: {' '.join(overrides)}")


if __name__ == "__main__":
    main()
