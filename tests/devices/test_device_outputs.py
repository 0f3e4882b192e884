"""Eval, export and render with the avatar on a device that is not the CPU
(tests/device_harness.py), and checkpoints and avatar files that move between devices:
a run trained on a device opens on the CPU and the other way round."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from avatarkit.avatar import checkpoint
from avatarkit.avatar.poses import dataset_pose
from avatarkit.avatar.run import load_run
from avatarkit.avatar.source import from_avatar_file, open_source, save_avatar
from avatarkit.engine import trainer as trainer_module
from avatarkit.engine.trainer import Trainer
from avatarkit.eval.evaluate import evaluate
from avatarkit.export.bake import bake
from avatarkit.export.render import render_view
from builders import compose_run, fast
from device_harness import host_backed_device, on_device

OVERRIDES = ["method=gart", *fast("gart"), "train.iterations=2", "train.checkpoint_every=2"]


def plain_cpu(value) -> bool:
    """Every tensor in ``value`` is an ordinary CPU tensor (what files must hold)."""
    if torch.is_tensor(value):
        return type(value) is torch.Tensor and value.device.type == "cpu"
    if isinstance(value, dict):
        return all(plain_cpu(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return all(plain_cpu(v) for v in value)
    return True


@pytest.fixture(scope="module")
def cpu_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("cpu_run")
    Trainer(compose_run(OVERRIDES), run_dir).fit()
    return run_dir


def test_a_run_trained_on_the_device_writes_cpu_checkpoints_and_resumes_on_the_cpu(tmp_path, monkeypatch):
    with host_backed_device() as device:
        monkeypatch.setattr(trainer_module, "resolve_device", lambda spec: device)
        Trainer(compose_run(OVERRIDES), tmp_path).fit()
    monkeypatch.undo()
    state = checkpoint.load(checkpoint.latest(tmp_path))
    assert plain_cpu(state) and state["step"] == 2
    cfg = compose_run([*OVERRIDES, "train.iterations=3"])
    resumed = Trainer(compose_run(OVERRIDES), tmp_path)
    resumed.load_state(state)
    resumed.cfg = cfg
    stats = resumed.train_step()
    assert math.isfinite(stats["loss"]) and resumed.avatar.device.type == "cpu"


def test_a_cpu_checkpoint_resumes_on_the_device(cpu_run, tmp_path, monkeypatch):
    state = checkpoint.load(checkpoint.latest(cpu_run))
    with host_backed_device() as device:
        monkeypatch.setattr(trainer_module, "resolve_device", lambda spec: device)
        trainer = Trainer(compose_run(OVERRIDES), tmp_path)
        trainer.load_state(state)
        assert all(on_device(p) for p in trainer.avatar.gaussians.params.values())
        assert all(on_device(v) for s in trainer.optimizer.state.values() for k, v in s.items() if k != "step")
        assert math.isfinite(trainer.train_step()["loss"])


def test_eval_on_the_device_matches_the_cpu(cpu_run):
    cpu = evaluate(load_run(cpu_run), cpu_run, ["val"], 2, False)
    with host_backed_device() as device:
        run = load_run(cpu_run, device)
        assert run.avatar.device == device
        dev = evaluate(run, cpu_run, ["val"], 2, False)
    # the cpu backend against the pure-PyTorch one that the device uses
    assert dev["splits"]["val"]["psnr"] == pytest.approx(cpu["splits"]["val"]["psnr"], abs=0.05)
    assert dev["timing"]["device"] == "meta" and cpu["timing"]["device"] == "cpu"


def test_export_and_render_on_the_device_match_the_cpu(cpu_run):
    cpu = open_source(str(cpu_run))
    frame = cpu.frames("test")[0]
    _, gs_cpu = cpu.posed(dataset_pose(cpu, "test", None))
    view_cpu = render_view(cpu, gs_cpu, frame)
    with host_backed_device() as device:
        source = open_source(str(cpu_run), device=device)
        _, gs = source.posed(dataset_pose(source, "test", None))
        assert on_device(gs.means)
        baked = bake(gs, source.sh_degree)
        view = render_view(source, gs, frame)
        means = baked.gaussians.means.cpu()
        rgb = view.rgb if isinstance(view.rgb, np.ndarray) else view.rgb.cpu().numpy()
    assert torch.allclose(means, bake(gs_cpu, cpu.sh_degree).gaussians.means, atol=1e-5)
    ref = view_cpu.rgb if isinstance(view_cpu.rgb, np.ndarray) else view_cpu.rgb.cpu().numpy()
    assert np.abs(rgb - ref).max() < 2e-3  # the torch backend against the cpu one


def test_an_avatar_file_from_the_device_opens_on_the_cpu_and_back(cpu_run, tmp_path):
    with host_backed_device() as device:
        source = open_source(str(cpu_run), device=device)
        path = save_avatar(tmp_path / "a.avatar", source)
    again = from_avatar_file(path)
    assert again.avatar.device.type == "cpu"
    ref = open_source(str(cpu_run))
    assert torch.equal(again.avatar.gaussians["means"], ref.avatar.gaussians["means"])
    with host_backed_device() as device:
        moved = open_source(str(path), device=device)
        assert on_device(moved.avatar.gaussians["means"])
        assert math.isfinite(float(moved.posed(dataset_pose(moved, "test", None))[1].means.sum()))


def test_the_viewer_poses_and_renders_on_the_device(cpu_run):
    from avatarkit.avatar.poses import sequence
    from avatarkit.viewer.server import AvatarViewer, ViewerSettings

    def shown(source) -> np.ndarray:
        poses, _ = sequence(source, "all", None)
        viewer = AvatarViewer(source, poses, ViewerSettings(port=0))
        try:
            viewer.frame.value = 1  # poses the avatar on this thread
            assert on_device(viewer._gs.means) == (source.avatar.device.type == "meta")
            return viewer.render(viewer._gs, source.frames("all")[0]).astype(np.float64) / 255
        finally:
            viewer.stop()

    cpu = shown(open_source(str(cpu_run)))
    with host_backed_device() as device:
        dev = shown(open_source(str(cpu_run), device=device))
    assert np.abs(dev - cpu).max() <= 2 / 255  # the torch backend against the cpu one, 8-bit
