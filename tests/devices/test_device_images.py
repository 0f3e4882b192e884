"""Training images on the device: kept there within train.device_images_mb, else sent each
step; the same values as the CPU path either way."""

from __future__ import annotations

import torch

from avatarkit.avatar.avatar import build_components
from avatarkit.engine.images import TrainingImages
from builders import FAST, compose_run
from device_harness import host_backed_device, on_device


def dataset():
    data, _, _ = build_components(compose_run([*FAST, "method=gauhuman"]))
    return data, data.frames("train")


def test_images_within_the_budget_stay_on_the_device_with_the_cpu_values():
    data, frames = dataset()
    cpu = TrainingImages(data, frames, 0.5, torch.device("cpu"), 2048.0)
    assert not cpu.keep  # the CPU path reads through the dataset's own cache every step
    with host_backed_device() as device:
        kept = TrainingImages(data, frames, 0.5, device, 2048.0)
        assert kept.keep and kept.bytes_needed() == sum(round(f.width / 2) * round(f.height / 2) * 16 for f in frames)
        first = kept.get(1)
        assert on_device(first[0]) and (first[1] is None or on_device(first[1]))
        assert kept.get(1)[0] is first[0]  # uploaded once
        ref = cpu.get(1)
        assert torch.equal(first[0].cpu(), ref[0]) and (ref[1] is None or torch.equal(first[1].cpu(), ref[1]))


def test_images_over_the_budget_are_sent_each_step(capsys):
    data, frames = dataset()
    with host_backed_device() as device:
        sent = TrainingImages(data, frames, 0.5, device, 0.0)
        assert not sent.keep and "over train.device_images_mb=0" in capsys.readouterr().err
        a, b = sent.get(0)[0], sent.get(0)[0]
        assert on_device(a) and a is not b and torch.equal(a.cpu(), b.cpu())
        assert sent.kept == {}
