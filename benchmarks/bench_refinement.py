"""What imperfect fits and cameras cost each method, and what refinement wins back.

For each chosen method and case, trains on the synthetic subject with the given noise
(``data.fit_noise`` / ``data.camera_noise``), then evaluates novel view (val: held-out
cameras at the training timesteps, posed with the refined parameters where the run learned
them) and novel pose (test) on every frame, and novel pose again on the first
``--tto-frames`` test frames without and with eval's test-time pose fit (``protocol.tto``),
twice: on a body GART's ZJU-MoCap settings (SGD 50 steps, lr 4e-3, ×0.5 every 20; on a head
Adam), and Adam for 100 steps (see :func:`tto_overrides`). Each finished run appends its row
to ``<out>/rows.jsonl``, so a stopped sweep keeps what it measured; ``--report`` prints the
Markdown table of the rows gathered so far.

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


def fit(joint_deg: float, head: bool) -> list[str]:
    """Tracker-like noise: ``joint_deg`` per joint and axis, half that on the root, and per
    degree 5 mm of translation on a body, 0.5 mm on a head (a head tracker's translation
    error is far below a body's)."""
    transl = joint_deg * (5e-4 if head else 5e-3)
    return [f"data.fit_noise.joint_deg={joint_deg}", f"data.fit_noise.root_deg={joint_deg / 2}",
            f"data.fit_noise.transl_m={transl:g}"]  # fmt: skip


#: case -> (train overrides given head or body, what it is)
CASES = {
    "clean": (lambda head: REFINE["off"], "exact fits and cameras, no refinement"),
    "clean_refined": (lambda head: REFINE["on"], "exact fits and cameras, the method's own refinement"),
    "fit1.5": (lambda head: fit(1.5, head) + REFINE["off"], "fit noise 1.5° per joint, no refinement"),
    "fit1.5_refined": (lambda head: fit(1.5, head) + REFINE["on"], "fit noise 1.5° per joint, the method's refinement"),
    "fit3": (lambda head: fit(3.0, head) + REFINE["off"], "fit noise 3° per joint, no refinement"),
    "fit3_refined": (lambda head: fit(3.0, head) + REFINE["on"], "fit noise 3° per joint, the method's refinement"),
    # the camera cases leave the poses alone, so that they compare with "clean"
    "pp05": (lambda head: ["data.camera_noise.principal_px=0.5"] + REFINE["off"],
             "principal point off by 0.5 px, no refinement"),
    "pp05_refined": (lambda head: ["data.camera_noise.principal_px=0.5", "train.refine_cameras.enabled=true"] + REFINE["off"],
                     "principal point off by 0.5 px, camera refinement"),
}


#: the test-time fits each run is scored with: name -> (results file stem, what it is)
TTO_FITS = {"tto_bench": "GART's ZJU-MoCap settings (a head: Adam 50 steps)", "tto_adam": "Adam, 100 steps, 1e-3"}


def tto_overrides(method: str, fit: str = "tto_bench") -> list[str]:
    """``tto_bench``: GART's ZJU-MoCap test-time fit on a body; on a head (no official one:
    GaussianAvatars has none) Adam 1e-3 on FLAME's rotations and translation, since SGD at
    GART's rate diverges on FLAME's parameters (36.7 → 21.2 dB measured on the exact fits).
    ``tto_adam``: avatarkit's own, Adam at 1e-3 for 100 steps, halved every 50, on the same
    parameters: the fit the SGD's small steps leave unfinished."""
    params = "[global_orient,neck_pose,jaw_pose,transl]" if method in HEAD_METHODS else "[global_orient,body_pose,transl]"
    common = ["protocol.tto.enabled=true", "protocol.tto.splits=[test]", f"protocol.tto.params={params}"]
    if fit == "tto_adam":
        return [*common, "protocol.tto.optimizer=adam", "protocol.tto.lr=1e-3", "protocol.tto.steps=100",
                "protocol.tto.decay_every=50"]  # fmt: skip
    common += ["protocol.tto.steps=50", "protocol.tto.decay_every=20"]
    if method in HEAD_METHODS:
        return [*common, "protocol.tto.optimizer=adam", "protocol.tto.lr=1e-3"]
    return [*common, "protocol.tto.lr=4e-3"]


def scores(results: Path) -> dict[str, float]:
    splits = json.loads(results.read_text())["splits"]
    return {name: split["psnr"] for name, split in splits.items()}


def run_case(method: str, case: str, out: Path, tto_frames: int, seed: int, extra: list[str]) -> dict:
    run_dir = out / f"{method}-{case}-s{seed}"
    overrides = [*CASES[case][0](method in HEAD_METHODS), *extra]
    avatarkit = [sys.executable, "-m", "avatarkit"]
    if not (run_dir / "results.json").is_file():  # a sweep run again keeps the runs it finished
        subprocess.run([*avatarkit, "train", f"method={method}", f"hydra.run.dir={run_dir}", "train.preview_every=0",
                        f"seed={seed}", *overrides], check=True)  # fmt: skip
        subprocess.run([*avatarkit, "eval", f"run={run_dir}", "write_images=false"], check=True)
    full = scores(run_dir / "results.json")
    tto = {}
    for fit in TTO_FITS:  # a run scored before a fit was added gains it without training again
        if not (run_dir / f"results-{fit}.json").is_file():
            subprocess.run([*avatarkit, "eval", f"run={run_dir}", "write_images=false", "splits=[test]",
                            f"max_frames={tto_frames}", f"protocol.name={fit}", *tto_overrides(method, fit)], check=True)  # fmt: skip
        tto[fit] = scores(run_dir / f"results-{fit}.json")
    return {"method": method, "case": case, "seed": seed, "novel_view": full["val"], "novel_pose": full["test"],
            "tto_frames": tto_frames, "novel_pose_subset": tto["tto_bench"]["test"],
            "novel_pose_tto": tto["tto_bench"]["test_tto"], "novel_pose_tto_adam": tto["tto_adam"]["test_tto"],
            "extra": extra, "run": str(run_dir)}  # fmt: skip


def report(out: Path) -> str:
    """The Markdown table of ``out``'s rows, the newest row of each run."""
    rows = [json.loads(line) for line in (out / "rows.jsonl").read_text().splitlines() if line.strip()]
    newest = {row["run"]: row for row in rows}
    lines = ["| method | case | novel view PSNR | novel pose PSNR | novel pose, first N test frames: given / "
             "test-time fit / Adam fit |", "|---|---|---|---|---|"]  # fmt: skip
    for r in newest.values():
        extra = f", {' '.join(r['extra'])}" if r.get("extra") else ""
        adam = f"{r['novel_pose_tto_adam']:.2f}" if "novel_pose_tto_adam" in r else "–"
        lines.append(f"| `{r['method']}` | {r['case']} ({CASES[r['case']][1]}{extra}) | {r['novel_view']:.2f} | "
                     f"{r['novel_pose']:.2f} | {r['novel_pose_subset']:.2f} / {r['novel_pose_tto']:.2f} / {adam} "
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
