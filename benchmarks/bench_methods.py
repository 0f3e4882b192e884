"""The four methods on the synthetic subjects: quality, where the error lies, training time, size.

Trains each method with its own config (`avatarkit train method=<m>`, GaussianAvatars on the
synthetic head, the others on the synthetic body), evaluates the novel-view (val) and
novel-pose (test) splits and prints a Markdown table. `--subjects` adds runs on other
subjects (`synth_body_sparse`: four training cameras; `default` is each method's own),
`--own-length` trains each method for its official run length instead of the subject
preset's 3000 steps. For every run the novel-view squared error is split into the
one-pixel silhouette band of the ground-truth mask, the interior and the background, and
the background's cost is given in dB: the novel-view PSNR the run would have with every
background pixel outside the band rendered exactly (floaters show there). `--report RUN...`
prints the rows of runs already trained and evaluated, without training. Extra overrides
per method go after `--set METHOD=OVERRIDE` (repeatable) and are printed under the table.
Training minutes are the training loop's own clock (eval's `train_time_s`).

    python benchmarks/bench_methods.py [--methods gaussianavatars gart hugs gauhuman] \\
        [--subjects default synth_body_sparse] [--own-length] [--set hugs=deformer.init_count=55000] \\
        [--out outputs/bench_methods]
    python benchmarks/bench_methods.py --report outputs/bench_methods/hugs-default
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from avatarkit.eval.metrics import psnr

METHODS = ["gaussianavatars", "gart", "hugs", "gauhuman"]
HEAD_METHODS = {"gaussianavatars"}


def run(method: str, subject: str, extra: list[str], out: Path) -> dict:
    """Trains and evaluates one method on one subject in fresh processes; returns its report."""
    run_dir = out / f"{method}-{subject}"
    data = [] if subject == "default" else [f"data={subject}"]
    subprocess.run([sys.executable, "-m", "avatarkit", "train", f"method={method}", *data, f"hydra.run.dir={run_dir}",
                    "train.preview_every=0", *extra], check=True)  # fmt: skip
    subprocess.run([sys.executable, "-m", "avatarkit", "eval", f"run={run_dir}"], check=True)
    return report(run_dir)


def silhouette_band(mask: np.ndarray) -> np.ndarray:
    """Pixels within one pixel of the mask's outline: its 3×3 dilation minus its 3×3 erosion. [H, W] bool"""
    inside = (mask > 0.5).astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    return cv2.dilate(inside, kernel) != cv2.erode(inside, kernel)


def error_split(pred_dir: Path) -> dict[str, float]:
    """Shares of the summed squared error over a split's predictions (band, interior,
    background), and the background's cost in dB of the mean per-frame PSNR.

    Args:
        pred_dir: ``predictions/<split>`` of a run, with ``color/``, ``gt-color/`` and ``mask/``.
    """
    sums = {"band": 0.0, "interior": 0.0, "background": 0.0}
    pixels = {k: 0 for k in sums}
    as_saved, clean = [], []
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
        as_saved.append(psnr(pred, gt))
        pred[regions["background"]] = gt[regions["background"]]
        clean.append(psnr(pred, gt))
    total = sum(sums.values()) or 1.0
    cost = float(np.mean(clean) - np.mean(as_saved)) if as_saved else 0.0
    return {**{f"{k}_share": v / total for k, v in sums.items()}, **{f"{k}_pixels": v for k, v in pixels.items()},
            "background_cost_db": cost}  # fmt: skip


def table_row(r: dict) -> str:
    """One Markdown row of a run's results.json, with ``error_split`` and ``wall_s`` added."""
    val, test, e = r["splits"]["val"], r["splits"]["test"], r["error_split"]
    minutes = "–" if r["wall_s"] is None else f"{r['wall_s'] / 60:.1f}"
    return (f"| {r['method']} | {r['subject']} | {r['checkpoint_step']} | {val['psnr']:.2f} / {val['ssim']:.4f} | "
            f"{test['psnr']:.2f} / {test['ssim']:.4f} | {e['band_share']:.0%} / {e['interior_share']:.0%} / "
            f"{e['background_share']:.0%} | {e['background_cost_db']:.2f} | {minutes} | "
            f"{r['num_gaussians']} | {r.get('seed', '')} |")  # fmt: skip


def report(run_dir: Path) -> dict:
    """results.json of a trained and evaluated run, with its error split and its training
    loop's own time (eval's ``train_time_s``; None where metrics.jsonl has none) as ``wall_s``."""
    results = json.loads((run_dir / "results.json").read_text())
    results["error_split"] = error_split(run_dir / "predictions" / "val")
    results["wall_s"] = results.get("timing", {}).get("train_time_s")
    return results


def print_table(rows: list[str]) -> None:
    print("| method | subject | steps | novel view PSNR / SSIM | novel pose PSNR / SSIM | novel-view error: band / "
          "interior / background | background cost (dB) | train min | Gaussians | seed |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=METHODS)
    parser.add_argument("--subjects", nargs="+", default=["default"],
                        help="'default' (each method's own subject) and/or data presets, e.g. synth_body_sparse")  # fmt: skip
    parser.add_argument("--own-length", action="store_true", help="train.iterations=null: the method's official length")
    parser.add_argument("--set", action="append", default=[], metavar="METHOD=OVERRIDE")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_methods"))
    parser.add_argument("--report", nargs="+", type=Path, metavar="RUN",
                        help="rows of runs already evaluated; trains nothing")  # fmt: skip
    args = parser.parse_args()
    rows = []
    if args.report:
        for run_dir in args.report:
            if not (run_dir / "results.json").is_file():
                sys.exit(f"{run_dir}: no results.json (run `avatarkit eval run={run_dir}` first)")
            rows.append(table_row(report(run_dir)))
        print_table(rows)
        return
    extra: dict[str, list[str]] = {}
    for item in args.set:
        method, override = item.split("=", 1)
        extra.setdefault(method, []).append(override)
    length = ["train.iterations=null"] if args.own_length else []
    for subject in args.subjects:
        for method in args.methods:
            if subject.startswith("synth_body") and method in HEAD_METHODS:
                continue  # a head method on the body subjects is not part of the table
            rows.append(table_row(run(method, subject, length + extra.get(method, []), args.out)))
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / "table.md").write_text("\n".join(rows) + "\n")
    print_table(rows)
    for method, overrides in extra.items():
        print(f"\n{method}: {' '.join(overrides)}")


if __name__ == "__main__":
    main()
