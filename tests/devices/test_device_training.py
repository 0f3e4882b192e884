"""One training step of every method, every deformer and densifier swap and the anny and
cage bodies, with every tensor on a device that is not the CPU (tests/device_harness.py):
a tensor made on the CPU, an op mixing devices or a numba kernel handed a device tensor
fails the step, as it would on CUDA."""

from __future__ import annotations

import math

import pytest
import torch

from avatarkit.engine import trainer as trainer_module
from avatarkit.engine.trainer import Trainer
from builders import FAST, compose_run, fast, group_options, method_names
from device_harness import host_backed_device, on_device

SMALL = {"hugs_per_gaussian": ["deformer.init_count=0", "deformer.weights.resolution=32",
                               "deformer.weights.prefit_steps=10"],
         "gart": ["deformer.weights.resolution=16", "deformer.weights.smoothing=2"]}  # fmt: skip
#: Every step densifies, prunes and resets opacities, so the densifiers' edits run on the device too.
EVERY_STEP = ["schedule.paper_iterations=2", "schedule.densify_from=0", "schedule.densify_until=100",
              "schedule.densify_every=1", "schedule.opacity_reset_every=2", "schedule.prune_big_after=0",
              "schedule.floors={}"]  # fmt: skip
#: Each method's own deformer and densifier run in its own case; a preset no method uses runs once,
#: with a method it composes with (the four methods' tests cover the rest).
OWN = {"gaussianavatars": ("triangle_binding", "binding_aware"), "gart": ("gart", "gart"),
       "hugs": ("hugs", "hugs"), "gauhuman": ("gauhuman", "gauhuman")}  # fmt: skip
#: Presets that are a method's own under another name: ``trimlp`` is ``deformer=hugs``.
SAME_AS_OWN = {"trimlp"}


def swap_cases() -> list[tuple[str, str, str]]:
    """(method, group, preset) for every deformer and densifier preset that is no method's own."""
    cases = []
    for index, group in enumerate(("deformer", "densifier")):
        own = {parts[index] for parts in OWN.values()}
        cases += [("gauhuman", group, preset) for preset in group_options(group) if preset not in own | SAME_AS_OWN]
    return cases


def train_on_device(overrides: list[str], tmp_path, monkeypatch, steps: int = 1) -> Trainer:
    """Builds and trains ``steps`` steps with every tensor on the host-backed device."""
    with host_backed_device() as device:
        monkeypatch.setattr(trainer_module, "resolve_device", lambda spec: device)
        cfg = compose_run([*overrides, *EVERY_STEP, f"train.iterations={steps}", "train.checkpoint_every=1000"])
        trainer = Trainer(cfg, tmp_path)
        for _ in range(steps):
            stats = trainer.train_step()
    assert math.isfinite(stats["loss"])
    return trainer


def assert_on_device(trainer: Trainer) -> None:
    g = trainer.avatar.gaussians
    stray = [k for k, v in {**dict(g.params), **g.attrs}.items() if not on_device(v)]
    stray += [f"deformer.{k}" for k, v in trainer.avatar.deformer.state_dict().items() if torch.is_tensor(v) and not on_device(v)]
    stray += [f"body.{k}" for k, v in trainer.avatar.body.state_dict().items() if not on_device(v)]
    assert stray == []
    for state in trainer.optimizer.state.values():
        assert all(on_device(v) for k, v in state.items() if k != "step")


#: EVERY_STEP makes the run its method's official length, so HUGS's heads would take their
#: 7,000 fit steps: ten show that the fit runs on the device.
OWN_SMALL = {"hugs": ["deformer.prefit_steps=10"]}


@pytest.mark.parametrize("method", method_names())
def test_a_method_trains_with_every_tensor_on_the_device(method, tmp_path, monkeypatch):
    overrides = [f"method={method}", *fast(method), *OWN_SMALL.get(method, [])]
    trainer = train_on_device(overrides, tmp_path, monkeypatch, steps=2)
    assert_on_device(trainer)


@pytest.mark.parametrize("method,group,preset", swap_cases(), ids=["-".join(c) for c in swap_cases()])
def test_a_swap_trains_on_the_device(method, group, preset, tmp_path, monkeypatch):
    overrides = [f"method={method}", f"{group}={preset}", *(fast(method) if group == "densifier" else FAST),
                 *(SMALL.get(preset, []) if group == "deformer" else [])]  # fmt: skip
    trainer = train_on_device(list(dict.fromkeys(overrides)), tmp_path, monkeypatch, steps=2)
    assert_on_device(trainer)


@pytest.mark.parametrize("body", ["anny", "cage"])
def test_the_anny_and_cage_bodies_train_on_the_device(body, tmp_path, monkeypatch):
    trainer = train_on_device(["method=gauhuman", *fast("gauhuman"), f"body_model={body}"], tmp_path, monkeypatch,
                              steps=2)  # fmt: skip
    assert_on_device(trainer)
