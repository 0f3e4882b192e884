"""What a glTF skin loses: each method's skinned export against its full model at novel poses.

Trains each method on its synthetic subject (the body methods on ``data=synth_body``,
GaussianAvatars on ``data=synth_head``), builds the skin that ``avatarkit export
format=gltf`` writes (canonical Gaussians, the deformer's own weights top-4 renormalised in
8 bits, no pose networks) and renders it at every novel-pose (test) frame and camera
through glTF's linear blend skinning (:func:`avatarkit.export.skin.skinned`). Printed per
method, as means over those images: the PSNR of the skinned export against the full
model's render (what the skin loses), and of each against the ground truth.
``--runs DIR...`` measures runs already trained instead. ``--player N`` also plays the
web player (``format=web``, three.js + Spark) in headless Chromium at the first N test
timesteps, each through its first test camera, and compares its screenshots with
avatarkit's render of the same skin (the acceptance test's measure, on trained avatars);
it needs npm, Chromium and Playwright, as ``tests/export/test_web_player.py`` does.

    python benchmarks/bench_skin_loss.py [--methods gart hugs gauhuman gaussianavatars] \\
        [--steps 3000] [--set hugs=deformer.init_count=20000] [--out outputs/bench_skin_loss]
    python benchmarks/bench_skin_loss.py --runs outputs/gart/synth_body/<timestamp> [--player 5]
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


def player_psnr(run_dir: Path, count: int, folder: Path) -> list[float]:
    """PSNRs of the web player's screenshots against avatarkit's render of the same skin at the
    first ``count`` test timesteps (each through its first test camera, at the dataset's size)."""
    tests = Path(__file__).resolve().parents[1] / "tests"
    sys.path[:0] = [str(tests), str(tests / "export"), str(tests / "viewer")]
    from browser import browser_page, screenshot
    from npm_packages import node_modules
    from test_web_player import serving

    from avatarkit.export.gltf import avatar_glb
    from avatarkit.export.web import gltf_camera, player_settings, write_web

    source = open_source(str(run_dir))
    poses, _ = sequence(source, "test", None)
    poses = poses[:count]
    glb = avatar_glb(source, poses, 25.0)
    frames = source.frames("test")
    write_web(folder, glb.data, "avatar.glb", "bench", player_settings(source, glb, frames[0], 25.0), node_modules())
    bg = torch.tensor(source.background, dtype=torch.float32)
    scores = []
    with serving(folder) as url, browser_page(max(900, frames[0].width + 50), max(700, frames[0].height + 100)) as page:
        page.goto(url + "/index.html")
        page.evaluate("async () => (await window.player).frameCount")
        for k, pose in enumerate(poses):
            cam = next(f for f in frames if f.timestep == pose.timestep)
            c = gltf_camera(cam, glb.world)
            page.evaluate("async ([k, K, w2c]) => { const p = await window.player; p.setCamera(K, w2c); "
                          "p.setFrame(k); await p.settle(); }", [k, c["K"], c["w2c"]])  # fmt: skip
            shot = screenshot(page, page.locator("canvas").first.bounding_box()).astype(np.float64) / 255
            with torch.no_grad():
                ref = source.avatar.render(skinned(glb.skin, glb.motion[k]), cam, bg).rgb.cpu().numpy()
            scores.append(psnr(shot, ref))
    return scores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=["gart", "hugs", "gauhuman", "gaussianavatars"])
    parser.add_argument("--steps", type=int, default=None, help="train.iterations (default: the subject's 3000)")
    parser.add_argument("--set", action="append", default=[], help="METHOD=OVERRIDE, repeatable")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_skin_loss"))
    parser.add_argument("--runs", nargs="+", type=Path, help="measure these trained runs instead")
    parser.add_argument("--player", type=int, default=0, help="also play N test timesteps in the web player")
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
    for r in runs if args.player else ():
        scores = player_psnr(r, args.player, args.out / f"player-{r.name}")
        print(f"\n{r}: web player vs avatarkit's render of the skin, dB: {' '.join(f'{v:.2f}' for v in scores)} "
              f"(min {min(scores):.2f})")


if __name__ == "__main__":
    main()
