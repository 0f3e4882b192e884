"""bench_methods_speed's arguments, its baseline worktree and its table (no training run: seconds)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

import bench_methods_speed as bench  # noqa: E402


@pytest.mark.parametrize("argv", [["--steps", "5"], ["--rounds", "0"], ["--methods", "nope"]])
def test_bad_arguments_exit_with_usage(argv, capsys):
    with pytest.raises(SystemExit) as stop:
        bench.parse(argv)
    assert stop.value.code == 2 and argv[-1] in capsys.readouterr().err


def test_defaults_are_every_method_full_run():
    args = bench.parse([])
    assert args.methods == list(bench.METHODS) and args.steps is None and args.baseline is None
    assert "train.iterations=40" in bench.train_args("gart", 40, [], Path("out"))
    assert not any(a.startswith("train.iterations") for a in bench.train_args("gart", None, [], Path("out")))


def test_baseline_worktree_imports_its_own_code_and_is_removed(tmp_path):
    tree = bench.add_worktree("HEAD", tmp_path)
    try:
        assert tree.commit == bench.git("rev-parse", "HEAD") and tree.path.parent == tmp_path
        stamp = bench.kernel_stamp(tree.commit)
        kernels = tree.path / "avatarkit" / "rasterizers" / "cpu_kernels.py"
        assert int(kernels.stat().st_mtime) == stamp  # the same path and time while the kernels are unchanged
        bench.check_import(tree)  # raises SystemExit if avatarkit came from elsewhere
        with pytest.raises(SystemExit, match="exists already"):
            bench.add_worktree("HEAD", tmp_path)
        wrong = bench.Tree("wrong", tmp_path / "elsewhere", tree.commit)
        with pytest.raises(SystemExit, match="resolves to"):
            bench.check_import(wrong)
    finally:
        bench.remove_worktree(tree)
    assert not tree.path.exists()
    listed = subprocess.run(["git", "worktree", "list"], cwd=bench.ROOT, capture_output=True, text=True).stdout
    assert str(tree.path) not in listed


def _metrics(run_dir: Path, step_ms: list[float], stages: bool) -> None:
    run_dir.mkdir()
    rows, elapsed = [], 0.0
    for i, ms in enumerate(step_ms):
        elapsed += ms / 1e3
        row = {"step": i + 1, "elapsed_s": elapsed, "psnr": 20.0 + i, "n": 100 + i, "loss": 1.0 / (i + 1)}
        if stages:
            row |= {f"stage_ms/{s}": ms / len(bench.STAGES) for s in bench.STAGES} | {"stage_ms/total": ms}
        rows.append(row)
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_run_is_read_back_and_tabulated_with_the_ratio(tmp_path):
    _metrics(tmp_path / "new", [500.0] + [10.0] * 11, stages=True)
    _metrics(tmp_path / "old", [900.0] + [20.0] * 11, stages=False)
    new, old = bench.read_run(tmp_path / "new"), bench.read_run(tmp_path / "old")
    old.losses[3] *= 1.001
    assert new.first_ms == pytest.approx(500) and new.median_ms == pytest.approx(10)
    assert new.gaussians == 111 and new.train_psnr == pytest.approx(statistics_mean(range(22, 32)))
    assert old.stages == {} and new.stages["total"] == pytest.approx(10)
    trees = [bench.Tree("working tree", tmp_path, "a" * 40), bench.Tree("baseline bbbbbbbb", tmp_path, "b" * 40)]
    text = bench.table({"gart": {"working tree": [new], "baseline bbbbbbbb": [old]}}, trees, steps=12)
    rows = [line for line in text.splitlines() if line.startswith("| gart")]
    assert "| 10.0 | 500 |" in rows[0] and rows[0].endswith("| 2.00× | 1.0e-03 |")
    assert rows[1].endswith("| 1.00× | – |")
    assert len(rows) == 3 and "(11 %)" in rows[2]  # one profile row: the baseline has no timer


def statistics_mean(values) -> float:
    values = list(values)
    return sum(values) / len(values)
