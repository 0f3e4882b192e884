"""The command line: one-line errors with a non-zero exit, Hydra features, `list`."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from avatarkit import registry

from builders import FAST



def avatarkit(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.run([sys.executable, "-m", "avatarkit", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)  # fmt: skip


@pytest.mark.parametrize(
    "args, needle",
    [
        (["train", "method=nope"], "Could not find 'method/nope'"),
        (["train", "data=nersemble", "data.root=/does/not/exist"], "/does/not/exist"),
        (["train", "train.iterations==3"], "Error parsing override"),
        (["train", "no_such_key=1"], "no_such_key"),
        (["train", "deformer.name=nope", *FAST], "unknown deformer 'nope'; registered: lbs, pose_residual, tet_cage, triangle_binding"),
        (["train", "deformer.bogus=1", *FAST], "Could not override 'deformer.bogus'"),
        (["eval", "run=/does/not/exist"], "not a run folder"),
        (["frobnicate"], "unknown command 'frobnicate'"),
    ],
)
def test_bad_input_gives_one_line_and_nonzero_exit(args, needle, tmp_path):
    proc = avatarkit(*args, cwd=tmp_path)
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert needle in lines[0] and "Traceback" not in proc.stderr
    assert not (tmp_path / "outputs").exists(), list((tmp_path / "outputs").rglob("*"))  # a refused run leaves nothing


def test_debug_flag_shows_the_traceback(tmp_path):
    proc = avatarkit("train", "data=nersemble", "data.root=/does/not/exist", "--debug", cwd=tmp_path)
    assert proc.returncode != 0 and "Traceback" in proc.stderr


def test_hydra_features_work(tmp_path):
    job = avatarkit("train", "method=gaussianavatars", "--cfg", "job", cwd=tmp_path)
    assert job.returncode == 0 and "triangle_binding" in job.stdout
    helps = avatarkit("train", "--help", cwd=tmp_path)
    assert helps.returncode == 0
    for group in ("method", "body_model", "deformer", "densifier", "rasterizer", "data", "debug"):
        assert f"{group}:" in helps.stdout


def test_train_eval_export_from_the_command_line(tmp_path):
    train = avatarkit("train", *FAST, cwd=tmp_path)
    assert train.returncode == 0, train.stderr
    runs = list((tmp_path / "outputs" / "gaussianavatars" / "synth_head").iterdir())
    assert len(runs) == 1 and (runs[0] / "config.yaml").is_file() and (runs[0] / "metrics.jsonl").is_file()
    assert not (runs[0] / "train.lock").exists()  # released when training ends
    ev = avatarkit("eval", "run=last", "max_frames=2", cwd=tmp_path)
    assert ev.returncode == 0, ev.stderr
    assert "novel view" in ev.stdout and "novel pose" in ev.stdout and (runs[0] / "results.json").is_file()
    record = json.loads((runs[0] / "results.json").read_text())
    ckpt = runs[0] / record["checkpoint"]
    assert record["checkpoint_step"] == int(ckpt.stem.split("-")[1])
    assert record["checkpoint_sha256"] == hashlib.sha256(ckpt.read_bytes()).hexdigest()
    assert record["config_sha256"] == hashlib.sha256((runs[0] / "config.yaml").read_bytes()).hexdigest()
    ex = avatarkit("export", f"run={runs[0]}", cwd=tmp_path)
    assert ex.returncode == 0, ex.stderr
    assert list((runs[0] / "export").glob("*.ply"))


def test_multirun_sweeps_overrides(tmp_path):
    proc = avatarkit("train", "-m", *FAST, "seed=0,1", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    runs = sorted((tmp_path / "outputs" / "multirun").glob("*/*/config.yaml"))
    assert len(runs) == 2


def test_list_prints_every_registry_and_entry(tmp_path):
    proc = avatarkit("list", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    registry.load_all()
    for kind, reg in registry.ALL.items():
        assert f"{kind}:" in proc.stdout
        for name in reg.names():
            assert f"  {name} " in proc.stdout
