"""profile_step's report on a real (tiny) training run: the groups it sums are the ops it saw."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

import profile_step  # noqa: E402


@pytest.mark.parametrize("argv", [["--steps", "0"], ["--warmup", "-1"], ["--top", "0"]])
def test_bad_arguments_exit_with_usage(argv):
    with pytest.raises(SystemExit) as stop:
        profile_step.parse(argv)
    assert stop.value.code == 2


def test_report_of_a_tiny_gauhuman_step():
    overrides = ["method=gauhuman", "debug=tiny"]
    wall, count, events = profile_step.profile(overrides, steps=2, warmup=1)
    by_name = {e.key for e in events}
    assert wall > 0 and count > 0
    assert {"Project", "PixelStage", "ProjectBackward", "PixelStageBackward"} <= by_name
    assert "aten::addmm" in by_name  # the LBS-offset MLP
    flops = sum(e.flops for e in events if e.key in profile_step.MATMUL) / 2
    # the offset MLP alone: 63→128, 128→128 ×2, 191→128, 128→24 per Gaussian, forward (2 FLOP a MAC)
    mlp = 2 * count * (63 * 128 + 2 * 128 * 128 + 191 * 128 + 128 * 24)
    assert flops >= mlp  # its backward and the LBS products come on top
    text = profile_step.table("gauhuman", ["debug=tiny"], 2, wall, count, events, top=5)
    assert f"{count} Gaussians" in text and "--set debug=tiny" in text
    assert text.count("\n| `") == 5  # the top rows
    assert "GFLOP at" in text and "the cpu rasterizer" in text
