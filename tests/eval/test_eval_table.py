"""Benchmark tables from results files: cells, means over complete rows, marks, the four formats, plots."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from avatarkit.eval import table as tables
from avatarkit.eval.protocol import Protocol


def fake_result(method, subject, seed, psnr, ssim, lpips=None, protocol=None, train_time=10.0):
    per_image = [{"image": f"{t:05d}_00", "timestep": t, "camera": 0, "psnr": psnr + d, "ssim": ssim, "lpips": lpips}
                 for t, d in zip(range(3), (-0.5, 0.0, 0.5))]  # fmt: skip
    split = {"frames": 3, "psnr": psnr, "psnr_std": 0.4, "ssim": ssim, "ssim_std": 0.0, "lpips": lpips,
             "lpips_std": None if lpips is None else 0.0, "render_fps": 50.0, "per_image": per_image}  # fmt: skip
    return {"format": "avatarkit-results-1", "method": method, "subject": subject, "seed": seed,
            "run": f"/runs/{method}/{subject}/{seed}", "checkpoint_step": 10,
            "protocol": (protocol or Protocol()).to_dict(), "_path": f"/runs/{method}/{subject}/{seed}/results.json",
            "timing": {"train_time_s": train_time, "eval_peak_memory_mb": 100.0, "render_fps": 50.0},
            "splits": {"val": split, "test": split}}  # fmt: skip


@pytest.fixture
def results():
    return [
        fake_result("a", "s1", 0, 30.0, 0.95, 0.10), fake_result("a", "s1", 1, 32.0, 0.97, 0.08),
        fake_result("a", "s2", 0, 28.0, 0.90, 0.12),
        fake_result("b", "s1", 0, 33.0, 0.96, 0.05, train_time=100.0), fake_result("b", "s2", 0, 27.0, 0.93, 0.09),
        fake_result("c", "s1", 0, 35.0, 0.99, 0.01),  # c has no s2: no mean
    ]  # fmt: skip


def test_cells_average_seeds_and_means_need_every_subject(results):
    blocks = tables.aggregate(results)
    assert [(b.protocol, b.split) for b in blocks] == [("nerfbaselines", "val"), ("nerfbaselines", "test")]
    b = blocks[0]
    assert b.methods == ["a", "b", "c"] and b.subjects == ["s1", "s2"] and b.metrics == ["psnr", "ssim", "lpips"]
    assert b.cells["psnr"]["a"]["s1"] == pytest.approx(31.0) and b.runs["a"]["s1"] == 2
    assert b.mean("psnr", "a") == pytest.approx((31.0 + 28.0) / 2)
    assert b.mean("psnr", "b") == pytest.approx(30.0)
    assert b.mean("psnr", "c") is None
    assert b.timing["train_time_s"]["b"] == pytest.approx(55.0)


def test_markdown_marks_best_bold_and_second_italic(results):
    header, rows = tables.metric_rows(tables.aggregate(results)[0], "psnr")
    assert header == ["method", "s1", "s2", "mean"]
    cells = {r[0][0]: r[1:] for r in rows}
    assert cells["c"][0] == ("35.00", "best") and cells["b"][0] == ("33.00", "second") and cells["a"][0] == ("31.00", "")
    assert cells["a"][1:] == [("28.00", "best"), ("29.50", "second")]
    assert cells["b"][1:] == [("27.00", "second"), ("30.00", "best")]
    assert cells["c"][1:] == [("–", ""), ("–", "")]  # no s2, so no mean
    _, lp_rows = tables.metric_rows(tables.aggregate(results)[0], "lpips")  # lower is better
    lp_cells = {r[0][0]: r[1:] for r in lp_rows}
    assert lp_cells["c"][0][1] == "best" and lp_cells["b"][0][1] == "second"
    md = tables.markdown(tables.aggregate(results))
    assert "| c | **35.00** | – | – |" in md and "| b | *33.00* | *27.00* | **30.00** |" in md


def test_the_four_formats_and_the_plots(results, tmp_path):
    files = tables.write_tables(results, tmp_path / "t")
    assert not [p.name for p in (tmp_path / "t").iterdir() if ".tmp" in p.name]  # written by rename
    rows = list(csv.DictReader(files["csv"].open()))
    psnr_a = next(r for r in rows if r["split"] == "val" and r["metric"] == "psnr" and r["method"] == "a")
    assert float(psnr_a["s1"]) == pytest.approx(31.0) and float(psnr_a["mean"]) == pytest.approx(29.5)
    psnr_c = next(r for r in rows if r["split"] == "val" and r["metric"] == "psnr" and r["method"] == "c")
    assert psnr_c["s2"] == "" and psnr_c["mean"] == ""
    data = json.loads(files["json"].read_text())
    val = next(b for b in data["blocks"] if b["split"] == "val")
    assert val["metrics"]["psnr"]["c"] == {"s1": 35.0, "mean": None} and len(data["runs"]) == 6
    tex = files["tex"].read_text()
    assert "\\textbf{35.00}" in tex and "\\textit{33.00}" in tex and "\\begin{tabular}{lrrr}" in tex
    for key in ("time_nerfbaselines", "frame_nerfbaselines"):
        png = files[key].read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_protocols_are_tabulated_apart_and_lpips_star_is_scaled(results):
    gauhuman = Protocol(name="gauhuman", lpips=Protocol().lpips.__class__(net="vgg", rescale=False, scale=1000.0))
    mixed = results + [fake_result("a", "s1", 0, 20.0, 0.5, 0.0123, protocol=gauhuman)]
    blocks = tables.aggregate(mixed)
    assert [(b.protocol, b.split) for b in blocks][:2] == [("gauhuman", "val"), ("gauhuman", "test")]
    assert blocks[0].cells["psnr"]["a"]["s1"] == 20.0  # not averaged with the other protocol's runs
    header, rows = tables.metric_rows(blocks[0], "lpips")
    assert rows[0][1] == ("12.30", "best")
    assert "LPIPS* (×1000)" in tables.markdown(blocks[:1])


def test_find_runs_and_missing_results(tmp_path):
    for name in ("multirun/x/0_a", "multirun/x/1_a", "single/r"):
        (tmp_path / name).mkdir(parents=True)
        (tmp_path / name / "config.yaml").write_text("{}")
    (tmp_path / "multirun/x/0_a/.hydra").mkdir()
    (tmp_path / "multirun/x/0_a/.hydra/config.yaml").write_text("{}")
    found = tables.find_runs(str(tmp_path / "**"))
    assert found == sorted([tmp_path / "multirun/x/0_a", tmp_path / "multirun/x/1_a", tmp_path / "single/r"])
    assert tables.find_runs([str(tmp_path / "multirun/x/*")]) == found[:2]
    with pytest.raises(Exception, match="no file or folder matches"):
        tables.find_runs(str(tmp_path / "nothing*"))
    with pytest.raises(Exception, match="no results to tabulate"):
        tables.write_tables(tables.load_results(found), tmp_path / "t")
    assert np.isnan(float("nan"))
