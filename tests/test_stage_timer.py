"""The stage timer: its stages add up to the step, the rasterizer's backward counts inside the
backward, and switched off it measures nothing and adds no keys."""

from __future__ import annotations

import time

import pytest

from avatarkit import stage_timer
from avatarkit.engine.trainer import Trainer
from avatarkit.stage_timer import StageTimer, timed
from builders import FAST, compose_run

TOP = ("pose", "raster_forward", "loss", "backward", "finite_checks", "optimiser", "densifier", "rest")


def test_nested_stages_and_rest_cover_the_step():
    timer = StageTimer()
    inner = timed("inner")(lambda: time.sleep(0.01))
    stage_timer.NESTED["inner"] = "outer"
    try:
        with timer.step():
            with timer.stage("outer"):
                inner()
            time.sleep(0.005)
    finally:
        del stage_timer.NESTED["inner"]
    t = timer.times
    assert t["inner"] >= 10 and t["outer"] >= t["inner"]
    assert t["rest"] >= 5
    assert t["outer"] + t["rest"] == pytest.approx(t["total"])
    assert inner() is None and stage_timer._running is None  # outside a timed step: a plain call


def test_off_adds_nothing():
    timer = StageTimer(enabled=False)
    with timer.step():
        with timer.stage("loss"):
            pass
    assert timer.times == {} and timer.stats() == {}


@pytest.fixture(scope="module")
def trainer(tmp_path_factory):
    return Trainer(compose_run([*FAST, "method=gaussianavatars", "train.iterations=6"]), tmp_path_factory.mktemp("run"))


def test_train_step_profile_sums_to_its_wall_time(trainer):
    trainer.stage_timer = StageTimer()
    trainer.train_step()  # compiles or loads the kernels
    for _ in range(2):
        start = time.perf_counter()
        stats = trainer.train_step()
        wall = (time.perf_counter() - start) * 1e3
        ms = {k.removeprefix("stage_ms/"): v for k, v in stats.items() if k.startswith("stage_ms/")}
        assert set(TOP) <= set(ms) and all(v >= 0 for v in ms.values()), ms
        assert sum(ms[k] for k in TOP) == pytest.approx(ms["total"], rel=1e-6)
        assert ms["total"] <= wall and ms["total"] == pytest.approx(wall, rel=0.05, abs=2.0)  # the step, no more
        assert 0 < ms["raster_backward"] <= ms["backward"]  # cpu rasterizer: both autograd functions


def test_train_step_without_timer_has_no_stage_keys(trainer):
    trainer.stage_timer = StageTimer(enabled=False)
    stats = trainer.train_step()
    assert "loss" in stats and not any(k.startswith("stage_ms/") for k in stats)
