"""Sweeps through Hydra's launchers and sweepers, aggregated into one table by one eval command."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from builders import FAST


def avatarkit(*args: str, cwd: Path, timeout: int = 900) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.run([sys.executable, "-m", "avatarkit", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)  # fmt: skip


#: The issue's sweep: two body methods × a body and a head subject; the body model follows the subject.
METHODS, SUBJECTS = ["gart", "gauhuman"], ["synth_body", "synth_head"]
SWEEP = [f"method={','.join(METHODS)}", f"data={','.join(SUBJECTS)}", *FAST]


def test_basic_launcher_sweeps_methods_subjects_and_seeds(tmp_path):
    """``avatarkit train -m method=gart,gauhuman data=synth_body,synth_head seed=0,1``, tiny."""
    sweep = tmp_path / "sweep"
    train = avatarkit("train", "-m", *SWEEP, "seed=0,1", "train.iterations=2", f"hydra.sweep.dir={sweep}", cwd=tmp_path)
    assert train.returncode == 0, train.stderr[-3000:]
    runs = {(c["method_name"], c["subject"], c["seed"]): c["body_model"]["name"]
            for c in (yaml.safe_load(p.read_text()) for p in sweep.glob("*/config.yaml"))}  # fmt: skip
    kind = {"synth_body": "smpl", "synth_head": "flame"}
    assert runs == {(m, s, seed): kind[s] for m in METHODS for s in SUBJECTS for seed in (0, 1)}


def test_submitit_sweep_of_two_methods_and_two_subjects_tabulates_its_runs(tmp_path):
    """Acceptance: 2 methods × 2 subjects × 1 seed through submitit_local, then one eval command."""
    sweep = tmp_path / "outputs" / "multirun" / "sweep"
    train = avatarkit("train", "-m", "hydra/launcher=submitit_local", *SWEEP, "train.iterations=2", "seed=0",
                      f"hydra.sweep.dir={sweep}", cwd=tmp_path)  # fmt: skip
    assert train.returncode == 0, train.stderr[-3000:]
    assert (sweep / ".submitit").is_dir()  # the jobs went through submitit
    runs = sorted(p.parent for p in sweep.glob("*/config.yaml"))
    assert len(runs) == 4
    ev = avatarkit("eval", f"runs={sweep}/*", f"table={tmp_path / 'table'}", "max_frames=2", cwd=tmp_path)
    assert ev.returncode == 0, ev.stderr[-3000:]
    table = json.loads((tmp_path / "table" / "table.json").read_text())
    per_run = [json.loads((r / "results.json").read_text()) for r in runs]
    methods, subjects = METHODS, SUBJECTS
    assert sorted({r["method"] for r in per_run}) == methods and sorted({r["subject"] for r in per_run}) == subjects
    for split in ("val", "test"):
        block = next(b for b in table["blocks"] if b["protocol"] == "nerfbaselines" and b["split"] == split)
        assert block["methods"] == sorted(methods) and block["subjects"] == subjects
        for r in per_run:
            for metric in ("psnr", "ssim"):
                assert block["metrics"][metric][r["method"]][r["subject"]] == r["splits"][split][metric]
        for m in methods:
            mine = [r["splits"][split]["psnr"] for r in per_run if r["method"] == m]
            assert block["metrics"]["psnr"][m]["mean"] == pytest.approx(np.mean(mine))
    md = (tmp_path / "table" / "table.md").read_text()
    best = max(methods, key=lambda m: np.mean([r["splits"]["val"]["psnr"] for r in per_run if r["method"] == m]))
    assert f"| {best} | **" in md
    for name in ("table.csv", "table.tex", "psnr_vs_time_nerfbaselines.png", "psnr_per_frame_nerfbaselines.png"):
        assert (tmp_path / "table" / name).stat().st_size > 0
    # A second eval reuses the results that match the checkpoints.
    again = avatarkit("eval", f"runs={sweep}/*", "max_frames=2", cwd=tmp_path)
    assert again.returncode == 0 and "evaluating" not in again.stdout and "PSNR" in again.stdout


def test_optuna_over_joblib_maximises_the_returned_psnr(tmp_path):
    """The train main returns the final train PSNR; Optuna's best value is the best run's."""
    sweep = tmp_path / "sweep"
    proc = avatarkit("train", "-m", "hydra/sweeper=optuna", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2",
                     "hydra.sweeper.n_trials=2", "hydra.sweeper.n_jobs=2", "hydra.sweeper.direction=maximize",
                     "lr.opacities=interval(0.01,0.1)", *FAST, "train.iterations=2", f"hydra.sweep.dir={sweep}",
                     cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    best = yaml.safe_load((sweep / "optimization_results.yaml").read_text())["best_value"]
    finals = [json.loads(p.read_text().splitlines()[-1])["psnr"] for p in sweep.glob("*/metrics.jsonl")]
    assert len(finals) == 2 and best == pytest.approx(max(finals))


def test_slurm_launcher_config_composes_with_its_documented_keys(tmp_path):
    proc = avatarkit("train", "hydra/launcher=slurm", "hydra.launcher.partition=long", "--cfg", "hydra", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    launcher = yaml.safe_load(proc.stdout)["hydra"]["launcher"]
    assert launcher["_target_"].endswith("submitit_launcher.SlurmLauncher")
    assert launcher["partition"] == "long" and launcher["gpus_per_node"] == 1 and launcher["timeout_min"] == 240
    assert launcher["mem_gb"] == 32 and launcher["array_parallelism"] == 16 and launcher["cpus_per_task"] == 8
