"""Training survives interruption: resume is bit-identical, SIGTERM saves and exits cleanly."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import torch

from avatarkit.avatar import checkpoint
from avatarkit.engine.trainer import Trainer
from builders import FAST, compose_run

# Densification and an opacity reset fall inside the run, so their state is exercised too.
RUN = [*FAST, "train.iterations=12", "train.checkpoint_every=100", "schedule.paper_iterations=12",
       "schedule.densify_from=2", "schedule.densify_every=3", "schedule.densify_until=12",
       "schedule.opacity_reset_every=8", "~schedule.floors", "+schedule.floors={}", "densifier.grad_threshold=1e-9"]  # fmt: skip


def test_n_steps_then_resume_equals_uninterrupted(tmp_path):
    cfg = compose_run(RUN)
    whole = Trainer(cfg, tmp_path / "whole")
    whole.fit()

    first = Trainer(cfg, tmp_path / "split")
    initial = len(first.avatar.gaussians)
    for _ in range(5):
        first.train_step()
    first.save()
    second = Trainer(cfg, tmp_path / "split")
    second.load_state(checkpoint.load(checkpoint.latest(tmp_path / "split")))
    assert second.step == 5
    second.fit()

    a, b = whole.avatar.gaussians, second.avatar.gaussians
    assert len(a) == len(b) != initial  # densification ran on both sides
    for name in a.params:
        assert torch.equal(a[name], b[name]), name
    assert torch.equal(a["binding"], b["binding"])


def test_sigterm_saves_a_checkpoint_and_resume_finishes(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    args = [sys.executable, "-m", "avatarkit", "train", *FAST, "train.iterations=400", "train.checkpoint_every=1000"]
    proc = subprocess.Popen(args, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = None
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and log is None:  # wait until training has begun
        found = list((tmp_path / "outputs").rglob("metrics.jsonl"))
        log = found[0] if found else None
        time.sleep(0.2)
    assert log is not None
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signal.SIGTERM, err
    run_dir = log.parent
    state = checkpoint.load(checkpoint.latest(run_dir))
    assert 0 < state["step"] < 400
    assert "resume with: avatarkit train resume=" in err

    resumed = subprocess.run([sys.executable, "-m", "avatarkit", "train", f"resume={run_dir}"], cwd=tmp_path,
                             env=env, capture_output=True, text=True, timeout=600)  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr
    assert checkpoint.load(checkpoint.latest(run_dir))["step"] == 400
    assert len(list((tmp_path / "outputs").rglob("config.yaml"))) == 2  # the run's and Hydra's copy only
