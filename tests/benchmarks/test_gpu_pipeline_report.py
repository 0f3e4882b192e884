"""gpu_pipeline_report's table from fake run folders in the formats the trainer and ``avatarkit eval`` write."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

import gpu_pipeline_report as report  # noqa: E402

from avatarkit.eval.evaluate import RESULTS_FORMAT  # noqa: E402


def log_line(step: int, elapsed: float, device_peak: float | None) -> str:
    """One line as ``Trainer.fit`` logs it: the window's mean stats, then step, count, time and memory."""
    entry = {"loss": 0.05, "psnr": 30.0, "n": 9000, "l1": 0.04, "ssim": 0.01, "step": step, "elapsed_s": elapsed,
             "peak_memory_mb": 900.0}  # fmt: skip
    if device_peak is not None:
        entry["peak_device_memory_mb"] = device_peak
    return json.dumps(entry)


def split(psnr: float | None) -> dict:
    """A split's summary as ``evaluate_split`` writes it (one frame)."""
    frame = {"image": "00000_00", "timestep": 0, "camera": 0, "psnr": psnr, "ssim": 0.98, "lpips": None}
    return {"frames": 1, "psnr": psnr, "psnr_std": 0.0, "ssim": 0.98, "ssim_std": 0.0, "lpips": None,
            "lpips_std": None, "render_s": 0.01, "render_fps": 100.0, "per_image": [frame]}  # fmt: skip


def results(splits: dict, train_time: float | None = 60.0, device_peak: float | None = 2048.4) -> dict:
    """results.json as ``evaluate`` writes it (the keys around the splits abridged)."""
    return {"format": RESULTS_FORMAT, "method": "gaussianavatars", "subject": "synth_head", "seed": 0,
            "checkpoint_step": 3000, "protocol": {"name": "nerfbaselines"}, "num_gaussians": 9000,
            "timing": {"train_time_s": train_time, "train_peak_memory_mb": 900.0,
                       "train_peak_device_memory_mb": device_peak, "render_fps": 100.0,
                       "eval_peak_memory_mb": 1000.0, "device": "cuda:0"},
            "splits": splits}  # fmt: skip


def rows(text: str) -> dict[str, list[str]]:
    """The table's cells by method (the column after the method's name first)."""
    body = [line for line in text.splitlines() if line.startswith("| ")][1:]
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in body]
    return {c[0]: c[1:] for c in cells}


@pytest.fixture
def runs(tmp_path) -> Path:
    """A finished run, a run stopped at the budget (torn last line, no results), one not started."""
    done = tmp_path / "gaussianavatars"
    done.mkdir()
    lines = [log_line(1500, 30.0, 1500.0), log_line(3000, 60.0, 2048.4), log_line(2999, 1.0, 10.0)[:40]]
    (done / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    (done / "results.json").write_text(json.dumps(results({"val": split(31.2345), "test": split(29.876)})))
    (tmp_path / "gaussianavatars.status").write_text("ok\n")
    stopped = tmp_path / "gart"
    stopped.mkdir()
    (stopped / "metrics.jsonl").write_text(log_line(800, 40.0, None) + "\n")
    (tmp_path / "gart.status").write_text("not finished: out of budget\n")
    (tmp_path / "gauhuman.status").write_text("not run: out of budget\n")
    return tmp_path


def test_table_holds_each_runs_figures(runs, tmp_path, capsys):
    out = tmp_path / "report" / "pipeline.md"
    report.main([str(runs), str(out), "--methods", "gaussianavatars", "gart", "gauhuman"])
    text = out.read_text()
    assert capsys.readouterr().out == text
    header = text.splitlines()[0]
    assert "steps/s" in header and "peak GPU memory (MB)" in header and "novel-pose PSNR (test)" in header
    table = rows(text)
    # the torn last line is skipped; the peak is the largest logged
    assert table["gaussianavatars"] == ["ok", "3000", "50.0", "60.0", "2048", "31.23", "29.88"]
    assert table["gart"] == ["not finished: out of budget", "800", "20.0", "40.0", "—", "—", "—"]
    assert table["gauhuman"] == ["not run: out of budget", "—", "—", "—", "—", "—", "—"]


def test_missing_keys_and_broken_files_show_a_dash(tmp_path):
    run = tmp_path / "hugs"
    run.mkdir()
    # No status file: the outcome is what the folder shows. No elapsed time or device memory
    # in the log: they come from results.json. A null PSNR, a missing split.
    (run / "metrics.jsonl").write_text(json.dumps({"step": 100, "peak_device_memory_mb": "n/a"}) + "\n[1, 2]\n")
    (run / "results.json").write_text(json.dumps(results({"val": split(None)}, train_time=25.0, device_peak=512.0)))
    assert rows(report.table(tmp_path, ["hugs"]))["hugs"] == ["evaluated", "100", "4.0", "25.0", "512", "—", "—"]
    (run / "results.json").write_text(json.dumps(results({"test": split(30.0)}, train_time=None, device_peak=None)))
    assert rows(report.table(tmp_path, ["hugs"]))["hugs"] == ["evaluated", "100", "—", "—", "—", "—", "30.00"]
    (run / "results.json").write_text('{"splits": {"val": ')  # torn
    (run / "metrics.jsonl").write_text("")
    assert rows(report.table(tmp_path, ["hugs"]))["hugs"] == ["not evaluated", *["—"] * 6]
    (run / "results.json").write_text(json.dumps({"splits": {"val": "psnr", "test": {"psnr": True}}}))
    assert rows(report.table(tmp_path, ["hugs", "gart"])) == {"hugs": ["evaluated", *["—"] * 6],
                                                              "gart": ["not run", *["—"] * 6]}  # fmt: skip
