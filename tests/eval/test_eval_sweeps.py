"""Sweeps through Hydra's launchers and sweepers, aggregated into one table by one eval command."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import yaml

from builders import FAST, compose_run, method_names


def avatarkit(*args: str, cwd: Path, timeout: int = 900) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.run([sys.executable, "-m", "avatarkit", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)  # fmt: skip


def two_methods() -> tuple[list[str], list[str]]:
    """Overrides that sweep two methods sharing a default subject, and the method names they give.

    Real methods are taken from conf/method/ as soon as two of them train on the same kind of
    subject; until then GaussianAvatars with two densifiers stands in for the second method.
    """
    by_subject: dict[str, list[str]] = defaultdict(list)
    for m in method_names():
        by_subject[compose_run([f"method={m}", *FAST])["subject"]].append(m)
    _, methods = max(sorted(by_subject.items()), key=lambda kv: len(kv[1]))
    if len(methods) >= 2:
        return [f"method={methods[0]},{methods[1]}"], methods[:2]
    label = "method_name=${hydra:runtime.choices.method}+${hydra:runtime.choices.densifier}"
    return ["method=gaussianavatars", "densifier=adc,binding_aware", label], ["gaussianavatars+adc", "gaussianavatars+binding_aware"]


def test_submitit_sweep_of_two_methods_and_two_subjects_tabulates_its_runs(tmp_path):
    """Acceptance: 2 methods × 2 subjects × 1 seed through submitit_local, then one eval command."""
    method_overrides, methods = two_methods()
    sweep = tmp_path / "outputs" / "multirun" / "sweep"
    train = avatarkit("train", "-m", "hydra/launcher=submitit_local", *method_overrides, *FAST, "train.iterations=2",
                      "data.seed=0,1", "subject=${hydra:runtime.choices.data}-${data.seed}", "seed=0",
                      f"hydra.sweep.dir={sweep}", cwd=tmp_path)  # fmt: skip
    assert train.returncode == 0, train.stderr[-3000:]
    assert (sweep / ".submitit").is_dir()  # the jobs went through submitit
    runs = sorted(p.parent for p in sweep.glob("*/config.yaml"))
    assert len(runs) == 4
    ev = avatarkit("eval", f"runs={sweep}/*", f"table={tmp_path / 'table'}", "max_frames=2", cwd=tmp_path)
    assert ev.returncode == 0, ev.stderr[-3000:]
    table = json.loads((tmp_path / "table" / "table.json").read_text())
    per_run = [json.loads((r / "results.json").read_text()) for r in runs]
    assert sorted({r["method"] for r in per_run}) == sorted(methods)
    subjects = sorted({r["subject"] for r in per_run})
    assert len(subjects) == 2 and all(s.endswith(("-0", "-1")) for s in subjects)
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
