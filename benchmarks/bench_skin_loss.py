"""What a glTF skin loses: each method's skinned export against its full model at novel poses.

Trains each method on its synthetic subject (the body methods on ``data=synth_body``,
GaussianAvatars on ``data=synth_head``), builds the skin that ``avatarkit export
format=gltf`` writes (canonical Gaussians, the deformer's own weights top-4 renormalised in
8 bits, no pose networks) and renders it at every novel-pose (test) frame and camera
through glTF's linear blend skinning (:func:`avatarkit.export.skin.skinned`). Printed per
method, as means over those images: the PSNR of the skinned export against the full
model's render (what the skin loses), and of each against the ground truth.
``--runs DIR...`` measures runs already trained instead.

    python benchmarks/bench_skin_loss.py [--methods gart hugs gauhuman gaussianavatars] \\
        [--steps 3000] [--set hugs=deformer.init_count=20000] [--out outputs/bench_skin_loss]
    python benchmarks/bench_skin_loss.py --runs outputs/gart/synth_body/<timestamp>
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from avatarkit.avatar.poses import sequence
from avatarkit.avatar.source import open_source
from avatarkit.eval.metrics import psnr
from avatarkit.export.skin import build_skin, motion, skinned

SUBJECTS = {"gaussianavatars": "synth_head", "gart": "synth_body", "hugs": "synth_body", "gauhuman": "synth_body"}


def train(method: str, steps: int | None, extra: list[str], out: Path) -> Path:
    """Trains one method on its synthetic subject in a fresh process; returns the run folder."""
    run_dir = out / method
    length = [] if steps is None else [f"train.iterations={steps}"]
    subprocess.run([sys.executable, "-m", "avatarkit", "train", f"method={method}", f"data={SUBJECTS[method]}",
                    f"hydra.run.dir={run_dir}", "train.preview_every=0", *length, *extra], check=True)  # fmt: skip
    return run_dir


def measure(run_dir: Path) -> dict[str, float | str | int]:
    """Mean PSNRs over the test split's frames: skinned vs full, skinned vs truth, full vs truth."""
    source = open_source(str(run_dir))
    skin = build_skin(source)
    poses, _ = sequence(source, "test", None)
    joints = motion(source, skin, poses)
    by_time = {p.timestep: i for i, p in enumerate(poses)}
    data = source.data()
    bg = torch.tensor(source.background, dtype=torch.float32)
    loss, skin_gt, full_gt = [], [], []
    with torch.no_grad():
        for frame in source.frames("test"):
            i = by_time[frame.timestep]
            full = source.avatar.render(source.posed(poses[i])[1], frame, bg).rgb.cpu().numpy()
            ours = source.avatar.render(skinned(skin, joints[i]), frame, bg).rgb.cpu().numpy()
            truth = data.load(frame)[0]
            loss.append(psnr(ours, full))
            skin_gt.append(psnr(ours, truth))
            full_gt.append(psnr(full, truth))
    return {"method": str(source.cfg.get("method_name")), "step": source.step, "gaussians": len(skin.gaussians.means),
            "images": len(loss), "skin_vs_full": float(np.mean(loss)), "skin_vs_truth": float(np.mean(skin_gt)),
            "full_vs_truth": float(np.mean(full_gt)), "left_out": "; ".join(skin.notes)}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=["gart", "hugs", "gauhuman", "gaussianavatars"])
    parser.add_argument("--steps", type=int, default=None, help="train.iterations (default: the subject's 3000)")
    parser.add_argument("--set", action="append", default=[], help="METHOD=OVERRIDE, repeatable")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_skin_loss"))
    parser.add_argument("--runs", nargs="+", type=Path, help="measure these trained runs instead")
    args = parser.parse_args()
    extra: dict[str, list[str]] = {}
    for item in args.set:
        method, override = item.split("=", 1)
        extra.setdefault(method, []).append(override)
    runs = args.runs or [train(m, args.steps, extra.get(m, []), args.out) for m in args.methods]
    rows = [measure(r) for r in runs]
    print("| method | steps | Gaussians | test images | skinned vs full (dB) | skinned vs truth | full vs truth | not in the skin |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['method']} | {r['step']} | {r['gaussians']} | {r['images']} | {r['skin_vs_full']:.2f} | "
              f"{r['skin_vs_truth']:.2f} | {r['full_vs_truth']:.2f} | {r['left_out'] or '—'} |")  # fmt: skip
    for method, overrides in extra.items():
        print(f"\n{method}: {' '.join(overrides)}")


if __name__ == "__main__":
    main()
