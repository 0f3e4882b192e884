"""Sizes that cannot fit are refused before anything is allocated, naming the knob."""

import pytest

from avatarkit import memory
from avatarkit.engine.trainer import Trainer
from avatarkit.errors import AvatarkitError
from builders import FAST, compose_run


def test_require_names_the_estimate_and_the_knob():
    memory.require(1024, "a small thing", "some.knob")
    with pytest.raises(AvatarkitError, match=r"a huge thing needs about .* available; lower some\.knob"):
        memory.require(10 * memory.available_bytes(), "a huge thing", "some.knob")


def test_a_billion_gaussians_are_refused_before_allocation(tmp_path):
    cfg = compose_run([*FAST, "deformer.gaussians_per_face=1000000000"])
    with pytest.raises(AvatarkitError, match=r"Gaussians .* lower deformer\.gaussians_per_face"):
        Trainer(cfg, tmp_path)


def test_estimates_grow_with_their_inputs():
    assert memory.gaussian_state_bytes(2000, 3) == 2 * memory.gaussian_state_bytes(1000, 3)
    assert memory.rasterizer_bytes(1000, 512, 512) > memory.rasterizer_bytes(1000, 128, 128)


def test_a_huge_synthetic_resolution_is_refused_before_generation(tmp_path):
    cfg = compose_run([*FAST, "data.resolution=200000"])
    with pytest.raises(AvatarkitError, match=r"synthetic subject .* lower data\.resolution"):
        Trainer(cfg, tmp_path)


def test_an_image_cache_larger_than_memory_is_refused(tmp_path):
    cfg = compose_run([*FAST, "data.cache_mb=1e12"])
    with pytest.raises(AvatarkitError, match=r"image cache .* lower data\.cache_mb"):
        Trainer(cfg, tmp_path)
