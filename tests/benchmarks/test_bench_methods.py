"""bench_methods' error split, background cost and report of evaluated runs (no training: seconds)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

import bench_methods as bench  # noqa: E402

H = W = 32


def write_frame(split: Path, name: str, pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> None:
    for folder, image in (("color", pred), ("gt-color", gt), ("mask", mask)):
        (split / folder).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(split / folder / name), image)


def frame_with_floater(split: Path, name: str, band_error: int, floater: int) -> None:
    """A white frame with a grey square body; the prediction is off by ``band_error`` on the
    square's outline and has one dark pixel of value ``floater`` in the background."""
    gt = np.full((H, W, 3), 255, np.uint8)
    gt[8:24, 8:24] = 128
    mask = np.zeros((H, W), np.uint8)
    mask[8:24, 8:24] = 255
    pred = gt.copy()
    band = bench.silhouette_band(mask.astype(np.float64) / 255)
    pred[band] = np.clip(pred[band].astype(int) - band_error, 0, 255).astype(np.uint8)
    pred[2, 2] = floater
    write_frame(split, name, pred, gt, mask)


def test_split_shares_and_background_cost_against_sums_by_hand(tmp_path):
    frame_with_floater(tmp_path, "00000_00.png", band_error=20, floater=55)
    frame_with_floater(tmp_path, "00001_00.png", band_error=20, floater=255)  # no floater
    split = bench.error_split(tmp_path)

    band = bench.silhouette_band(cv2.imread(str(tmp_path / "mask" / "00000_00.png"), 0) / 255.0)
    n_band = int(band.sum())
    band_sq = 2 * n_band * 3 * (20 / 255) ** 2  # both frames, three channels
    floater_sq = 3 * (200 / 255) ** 2
    assert split["band_share"] == pytest.approx(band_sq / (band_sq + floater_sq), rel=1e-9)
    assert split["background_share"] == pytest.approx(floater_sq / (band_sq + floater_sq), rel=1e-9)
    assert split["interior_share"] == 0.0
    assert split["band_pixels"] == 2 * n_band
    assert split["interior_pixels"] == 2 * (16 * 16 - int(band[8:24, 8:24].sum()))

    def frame_psnr(sq_sum: float) -> float:
        return -10 * np.log10(sq_sum / (H * W * 3))

    one_band = n_band * 3 * (20 / 255) ** 2
    as_saved = (frame_psnr(one_band + floater_sq) + frame_psnr(one_band)) / 2
    assert split["background_cost_db"] == pytest.approx(frame_psnr(one_band) - as_saved, rel=1e-9)
    assert split["background_cost_db"] > 0.5  # the one floater is most of that frame's error


def test_report_reads_an_evaluated_run_and_tabulates_it(tmp_path, capsys, monkeypatch):
    run = tmp_path / "hugs-default"
    frame_with_floater(run / "predictions" / "val", "00000_00.png", band_error=10, floater=255)
    splits = {"val": {"psnr": 36.17, "ssim": 0.99221}, "test": {"psnr": 36.7, "ssim": 0.993}}
    results = {"method": "hugs", "subject": "synth_body", "seed": 1, "checkpoint_step": 3000,
               "num_gaussians": 179088, "splits": splits, "timing": {"train_time_s": 5471.6}}  # fmt: skip
    (run / "results.json").write_text(json.dumps(results))
    monkeypatch.setattr(sys, "argv", ["bench_methods.py", "--report", str(run)])
    bench.main()
    row = capsys.readouterr().out.splitlines()[-1]
    assert row == ("| hugs | synth_body | 3000 | 36.17 / 0.9922 | 36.70 / 0.9930 | 100% / 0% / 0% | 0.00 | 91.2 | "
                   "179088 | 1 |")

    monkeypatch.setattr(sys, "argv", ["bench_methods.py", "--report", str(tmp_path / "missing")])
    with pytest.raises(SystemExit, match="no results.json"):
        bench.main()
