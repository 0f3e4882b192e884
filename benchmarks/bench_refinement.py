"""What imperfect fits and cameras cost each method, and what refinement wins back.

For each chosen method and case, trains on the synthetic subject with the given noise
(``data.fit_noise`` / ``data.camera_noise``), then evaluates novel view (val: held-out
cameras at the training timesteps, posed with the refined parameters where the run learned
them) and novel pose (test) on every frame, and novel pose again on the first
``--tto-frames`` test frames with and without eval's test-time pose fit (``protocol.tto``:
GART's ZJU-MoCap settings, SGD 50 steps, lr 4e-3, ×0.5 every 20). Each finished run
appends its row to ``<out>/rows.jsonl``, so a stopped sweep keeps what it measured;
``--report`` prints the Markdown table of the rows gathered so far.

    python benchmarks/bench_refinement.py --methods gaussianavatars gart --cases clean fit3 fit3_refined
    python benchmarks/bench_refinement.py --methods gart --cases clean pp05 pp05_refined --set train.iterations=1000
    python benchmarks/bench_refinement.py --report --out outputs/bench_refinement
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

HEAD_METHODS = {"gaussianavatars"}
#: The official refinement of each method that has one, switched off or on by these overrides.
REFINE = {"off": ["train.refine_poses.enabled=false"], "on": []}


def fit(joint_deg: float) -> list[str]:
    """Tracker-like noise: ``joint_deg`` per joint and axis, half that on the root, 1 cm per 2°."""
    return [f"data.fit_noise.joint_deg={joint_deg}", f"data.fit_noise.root_deg={joint_deg / 2}",
            f"data.fit_noise.transl_m={joint_deg / 200}"]  # fmt: skip


#: case -> (train overrides, what it is)
CASES = {
    "clean": (REFINE["off"], "exact fits and cameras, no refinement"),
    "clean_refined": (REFINE["on"], "exact fits and cameras, the method's own refinement"),
    "fit1.5": (fit(1.5) + REFINE["off"], "fit noise 1.5° per joint, no refinement"),
    "fit1.5_refined": (fit(1.5) + REFINE["on"], "fit noise 1.5° per joint, the method's refinement"),
    "fit3": (fit(3.0) + REFINE["off"], "fit noise 3° per joint, no refinement"),
    "fit3_refined": (fit(3.0) + REFINE["on"], "fit noise 3° per joint, the method's refinement"),
    # the camera cases leave the poses alone, so that they compare with "clean"
    "pp05": (["data.camera_noise.principal_px=0.5"] + REFINE["off"], "principal point off by 0.5 px, no refinement"),
    "pp05_refined": (["data.camera_noise.principal_px=0.5", "train.refine_cameras.enabled=true"] + REFINE["off"],
                     "principal point off by 0.5 px, camera refinement"),
}


def tto_overrides(method: str) -> list[str]:
    params = ("[global_orient,neck_pose,jaw_pose,transl,expression]" if method in HEAD_METHODS
              else "[global_orient,body_pose,transl]")  # fmt: skip
    return ["protocol.tto.enabled=true", "protocol.tto.splits=[test]", "protocol.tto.steps=50", "protocol.tto.lr=4e-3",
            "protocol.tto.decay_every=20", f"protocol.tto.params={params}"]  # fmt: skip


def scores(results: Path) -> dict[str, float]:
    splits = json.loads(results.read_text())["splits"]
    return {name: split["metrics"]["psnr"] for name, split in splits.items()}


def run_case(method: str, case: str, out: Path, tto_frames: int, seed: int, extra: list[str]) -> dict:
    run_dir = out / f"{method}-{case}-s{seed}"
    overrides = [*CASES[case][0], *extra]
    avatarkit = [sys.executable, "-m", "avatarkit"]
    subprocess.run([*avatarkit, "train", f"method={method}", f"hydra.run.dir={run_dir}", "train.preview_every=0",
                    f"seed={seed}", *overrides], check=True)  # fmt: skip
    subprocess.run([*avatarkit, "eval", f"run={run_dir}", "write_images=false"], check=True)
    full = scores(run_dir / "results.json")
    subprocess.run([*avatarkit, "eval", f"run={run_dir}", "write_images=false", "splits=[test]",
                    f"max_frames={tto_frames}", "protocol.name=tto_bench", *tto_overrides(method)], check=True)  # fmt: skip
    tto = scores(run_dir / "results-tto_bench.json")
    return {"method": method, "case": case, "seed": seed, "novel_view": full["val"], "novel_pose": full["test"],
            "tto_frames": tto_frames, "novel_pose_subset": tto["test"], "novel_pose_tto": tto["test_tto"],
            "extra": extra, "run": str(run_dir)}  # fmt: skip


def report(out: Path) -> str:
    rows = [json.loads(line) for line in (out / "rows.jsonl").read_text().splitlines() if line.strip()]
    lines = ["| method | case | novel view PSNR | novel pose PSNR | novel pose, first N test frames: given / test-time fit |",
             "|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        extra = f", {' '.join(r['extra'])}" if r.get("extra") else ""
        lines.append(f"| `{r['method']}` | {r['case']} ({CASES[r['case']][1]}{extra}) | {r['novel_view']:.2f} | "
                     f"{r['novel_pose']:.2f} | {r['novel_pose_subset']:.2f} / {r['novel_pose_tto']:.2f} "
                     f"(N = {r['tto_frames']}) |")  # fmt: skip
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", nargs="+", default=["gaussianavatars", "gart"])
    parser.add_argument("--cases", nargs="+", default=["clean", "fit3", "fit3_refined"], choices=sorted(CASES))
    parser.add_argument("--tto-frames", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_refinement"))
    parser.add_argument("--set", nargs="*", default=[], dest="extra", help="further train overrides for every run")
    parser.add_argument("--report", action="store_true", help="print the table of the rows gathered so far")
    args = parser.parse_args()
    if not args.report:
        args.out.mkdir(parents=True, exist_ok=True)
        for method in args.methods:
            for case in args.cases:
                row = run_case(method, case, args.out, args.tto_frames, args.seed, args.extra)
                with (args.out / "rows.jsonl").open("a") as f:
                    f.write(json.dumps(row) + "\n")
    print(report(args.out))


if __name__ == "__main__":
    main()
