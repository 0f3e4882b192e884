"""Numerical faults are caught at the step they appear; killed runs and hostile files do no harm."""

from __future__ import annotations

import errno
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from avatarkit.avatar import checkpoint
from avatarkit.engine.trainer import NonFiniteError, Trainer, append_line
from avatarkit.errors import AvatarkitError
from builders import FAST, compose_run


def poison(trainer: Trainer) -> None:
    with torch.no_grad():
        trainer.avatar.gaussians["sh_dc"].fill_(float("nan"))


def test_nan_stops_with_the_step_and_the_group(tmp_path):
    trainer = Trainer(compose_run([*FAST, "train.iterations=6"]), tmp_path)
    trainer.train_step()
    trainer.train_step()
    poison(trainer)
    with pytest.raises(NonFiniteError, match=r"step 3: loss 'total' has 1 non-finite value"):
        trainer.train_step()
    assert trainer.step == 2  # the faulty update was not applied


def test_nan_in_a_gradient_names_its_parameter_group(tmp_path):
    trainer = Trainer(compose_run([*FAST, "train.iterations=6"]), tmp_path)
    hook = trainer.avatar.gaussians["quats"].register_hook(lambda g: g * float("nan"))
    with pytest.raises(NonFiniteError, match=r"step 1: gradient 'quats' has \d+ non-finite value"):
        trainer.train_step()
    hook.remove()


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_finite_check_counts_exactly_what_its_one_sum_flags(bad):
    holder = type("Step", (), {"step": 6})()
    big = torch.full((4, 3), 3e38)  # finite values whose sum overflows: not a fault
    Trainer._check_finite(holder, "parameter", {"means": big, "none": None, "scales": -big})
    t = torch.zeros(5, 2)
    t[1, 0] = t[3, 1] = bad
    with pytest.raises(NonFiniteError, match=r"step 7: parameter 'scales' has 2 non-finite value"):
        Trainer._check_finite(holder, "parameter", {"means": big, "scales": t})


def test_rollback_returns_to_the_last_checkpoint_with_lower_learning_rates(tmp_path):
    cfg = compose_run([*FAST, "train.iterations=8", "train.checkpoint_every=2", "train.on_nonfinite=rollback"])

    class FaultyOnce(Trainer):
        poisoned = False

        def train_step(self):
            if self.step == 5 and not self.poisoned:
                self.poisoned = True
                poison(self)
            return super().train_step()

    trainer = FaultyOnce(cfg, tmp_path)
    trainer.fit()
    assert trainer.poisoned and trainer.step == 8 and trainer.lr_scale == 0.5
    assert all(torch.isfinite(p).all() for p in trainer.avatar.gaussians.params.values())


def _wait_for_checkpoint(root: Path, timeout: float = 300) -> Path:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = [p for p in root.rglob("step-*.pt")]
        if found:
            return found[0].parent.parent
        time.sleep(0.05)
    raise AssertionError("no checkpoint appeared")


def test_sigkill_at_random_points_leaves_a_loadable_checkpoint(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    rng = random.Random(0)
    args = ["train", *FAST, "train.iterations=100000", "train.checkpoint_every=1", "train.log_every=1"]
    run_dir = None
    for round_ in range(3):
        cmd = [sys.executable, "-m", "avatarkit", *(args if run_dir is None else ["train", f"resume={run_dir}"])]
        proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        found = _wait_for_checkpoint(tmp_path / "outputs")
        run_dir = run_dir or found
        before = checkpoint.load(checkpoint.latest(run_dir))["step"]
        time.sleep(rng.uniform(0.2, 1.5))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
        state = checkpoint.load(checkpoint.latest(run_dir))  # every file there is whole
        assert state["step"] >= before, round_
        for ckpt in (run_dir / "checkpoints").glob("step-*.pt"):
            checkpoint.load(ckpt)


class _Payload:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_checkpoint_that_runs_code_is_refused(tmp_path):
    marker = tmp_path / "payload-ran"
    path = tmp_path / "checkpoints" / "step-0000001.pt"
    path.parent.mkdir()
    torch.save({"step": 1, "gaussians": _Payload(marker)}, path)
    with pytest.raises(AvatarkitError, match="not a loadable avatarkit checkpoint"):
        checkpoint.load(path)
    assert not marker.exists()


def test_a_full_disk_while_logging_names_the_metrics_file(tmp_path):
    class FullDisk:
        def write(self, text):
            raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(AvatarkitError, match=f"disk full while writing {tmp_path / 'metrics.jsonl'}"):
        append_line(FullDisk(), tmp_path / "metrics.jsonl", "{}")
