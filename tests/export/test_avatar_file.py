"""The avatar file: lossless, loads without running code or the dataset, and seeds training."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml

from avatarkit.engine.trainer import Trainer
from avatarkit.errors import AvatarkitError
from avatarkit.avatar import avatar_file
from avatarkit.avatar.poses import dataset_pose
from avatarkit.avatar.source import open_source, save_avatar
from avatarkit.engine.init_from import start_training_from
from builders import FAST, compose_run


@pytest.fixture(scope="module")
def saved(tiny_run, tmp_path_factory):
    path = tmp_path_factory.mktemp("avatar") / "head.avatar"
    save_avatar(path, open_source(str(tiny_run)))
    return path


def test_round_trip_is_lossless(tiny_run, saved):
    run, back = open_source(str(tiny_run)), open_source(str(saved))
    a, b = run.avatar.gaussians.tensors(), back.avatar.gaussians.tensors()
    assert sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)
    assert back.step == run.step and back.sh_degree == run.sh_degree and back.background == run.background
    sa, sb = run.avatar.deformer.state_dict(), back.avatar.deformer.state_dict()
    assert sorted(sa) == sorted(sb) and all(torch.equal(sa[k], sb[k]) for k in sa)
    for split in ("train", "val", "test"):
        fa, fb = run.frames(split), back.frames(split)
        ids = lambda frames: [(f.camera, f.timestep, f.width, f.height) for f in frames]  # noqa: E731
        assert ids(fa) == ids(fb)
        for x, y in zip(fa, fb):
            np.testing.assert_array_equal(x.K, y.K)
            np.testing.assert_array_equal(x.w2c, y.w2c)
    assert sorted(run.params) == sorted(back.params)
    for t in run.params:
        _, ga = run.posed(dataset_pose(run, "all", t))
        _, gb = back.posed(dataset_pose(back, "all", t))
        for name in ("means", "quats", "scales", "opacities", "sh"):
            assert torch.equal(getattr(ga, name), getattr(gb, name)), (t, name)


def test_loading_runs_no_code(tmp_path):
    marker = tmp_path / "code_ran"

    class Payload:
        def __reduce__(self):
            return (marker.touch, ())

    bad = tmp_path / "evil.avatar"
    torch.save({"format": avatar_file.FORMAT, "config": Payload()}, bad)
    with pytest.raises(AvatarkitError, match="not a loadable avatarkit avatar file"):
        avatar_file.read(bad)
    assert not marker.exists()


def test_wrong_body_model_file_is_refused(saved, tmp_path):
    state = avatar_file.read(saved)
    state["body_model"]["sha256"] = "0" * 64
    other = tmp_path / "other.avatar"
    avatar_file.write(other, state)
    with pytest.raises(AvatarkitError, match="not the file the avatar was trained with"):
        open_source(str(other))


def test_plays_and_renders_without_the_dataset(saved, tmp_path):
    state = avatar_file.read(saved)
    cfg = yaml.safe_load(state["config"])
    cfg["data"] = {"name": "nersemble", "root": str(tmp_path / "gone")}
    state["config"] = yaml.safe_dump(cfg)
    alone = tmp_path / "alone.avatar"
    avatar_file.write(alone, state)
    run = lambda *a: subprocess.run([sys.executable, "-m", "avatarkit", "render", f"run={alone}", *a],  # noqa: E731
                                    cwd=tmp_path, capture_output=True, text=True, timeout=600)  # fmt: skip
    ok = run("split=all", f"out={tmp_path / 'motion'}")
    assert ok.returncode == 0, ok.stderr
    assert (tmp_path / "motion" / "motion_all_cam00.mp4").stat().st_size > 0
    fails = run("mode=compare", "split=val")
    lines = [line for line in fails.stderr.splitlines() if line.strip()]
    assert fails.returncode == 2 and len(lines) == 1 and "dataset the avatar was trained on is not available" in lines[0]


def test_training_continues_from_an_avatar_file(saved, tmp_path):
    cfg = compose_run(["method=gaussianavatars", *FAST, "train.iterations=2", f"init_from={saved}"])
    assert cfg["init_from"] == str(saved)
    trainer = Trainer(cfg, tmp_path / "continued")
    start_training_from(trainer, saved)
    stored = avatar_file.read(saved)["gaussians"]["params"]
    assert all(torch.equal(trainer.avatar.gaussians[k], v) for k, v in stored.items())
    stats = trainer.fit()
    assert trainer.step == 2 and np.isfinite(stats["loss"])
    assert not torch.equal(trainer.avatar.gaussians["means"], stored["means"])  # it trained on from there


def test_an_avatar_of_another_shape_is_refused(saved, tmp_path):
    cfg = compose_run(["method=gaussianavatars", *FAST, "train.sh_degree=1"])
    with pytest.raises(AvatarkitError, match="sh_rest"):
        start_training_from(Trainer(cfg, tmp_path / "other"), saved)
