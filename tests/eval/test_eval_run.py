"""``evaluate`` on a tiny trained run: results files, predictions, timing, LPIPS, test-time refinement."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from avatarkit.avatar.body_box import box_mask
from avatarkit.data.images import read_rgb
from avatarkit.avatar.avatar import body_args
from avatarkit.avatar.run import load_run
from avatarkit.engine.trainer import Trainer
from avatarkit.errors import AvatarkitError
from avatarkit.eval import lpips as lp
from avatarkit.eval import metrics
from avatarkit.eval.evaluate import evaluate
from avatarkit.eval.protocol import Protocol, TTOSettings
from avatarkit.eval.tto import refine_pose

from builders import FAST, compose_run
from test_eval_protocols import preset


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("run")
    # Full-size 64² images: evaluation renders at the training scale, and LPIPS needs 32² or more.
    Trainer(compose_run(["method=gaussianavatars", *FAST, "train.iterations=6", "train.image_scale=1.0"]), path).fit()
    return path


def _no_lpips_weights(monkeypatch, tmp_path):
    for env in (*lp.ENV_BACKBONE.values(), lp.ENV_HEADS):
        monkeypatch.delenv(env, raising=False)
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))


def test_results_file_holds_what_the_predictions_show(run_dir, lpips_weights):
    weights = {"alex": str(lpips_weights["alex"]), "vgg": None, "heads": str(lpips_weights["heads"])}
    results = evaluate(load_run(run_dir), run_dir, ["val", "test"], 3, True, Protocol(), weights)
    saved = json.loads((run_dir / "results.json").read_text())
    assert saved["splits"]["val"]["psnr"] == pytest.approx(results["splits"]["val"]["psnr"])
    assert saved["method"] == "gaussianavatars" and saved["subject"] == "synth_head" and saved["checkpoint_step"] == 6
    assert saved["checkpoint"] == "checkpoints/step-0000006.pt" and saved["protocol"]["name"] == "nerfbaselines"
    assert saved["lpips"]["backbone"] == str(lpips_weights["alex"])
    timing = saved["timing"]
    assert timing["train_time_s"] > 0 and timing["render_fps"] > 0 and timing["eval_peak_memory_mb"] > 0
    for split in ("val", "test"):
        summary = saved["splits"][split]
        assert summary["frames"] == len(summary["per_image"]) == 3
        for key in ("psnr", "ssim", "lpips"):
            values = [p[key] for p in summary["per_image"]]
            assert summary[key] == pytest.approx(np.mean(values)) and summary[f"{key}_std"] == pytest.approx(np.std(values))
        # The protocol quantises, so the saved PNGs are exactly what was measured.
        for p in summary["per_image"]:
            folder = run_dir / "predictions" / split
            pred, _ = read_rgb(folder / "color" / f"{p['image']}.png", (1.0, 1.0, 1.0))
            gt, _ = read_rgb(folder / "gt-color" / f"{p['image']}.png", (1.0, 1.0, 1.0))
            pred, gt = pred.astype(np.float64), gt.astype(np.float64)
            assert p["psnr"] == pytest.approx(peak_signal_noise_ratio(gt, pred, data_range=1.0), abs=1e-6)
            ref = structural_similarity(pred, gt, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                        data_range=1.0, channel_axis=-1)  # fmt: skip
            assert p["ssim"] == pytest.approx(ref, abs=1e-4)
            assert (folder / "mask" / f"{p['image']}.png").is_file() and (folder / "error" / f"{p['image']}.png").is_file()
    info = json.loads((run_dir / "predictions" / "info.json").read_text())
    assert info["protocol"]["name"] == "nerfbaselines"


def test_gauhuman_protocol_fills_outside_the_box_and_records_missing_lpips(run_dir, monkeypatch, tmp_path, capsys):
    _no_lpips_weights(monkeypatch, tmp_path)
    run = load_run(run_dir)
    results = evaluate(run, run_dir, ["test"], 2, True, preset("gauhuman"))
    assert "LPIPS-vgg skipped" in capsys.readouterr().out
    saved = json.loads((run_dir / "results-gauhuman.json").read_text())
    assert saved["lpips"]["skipped"].startswith("LPIPS-vgg skipped") and saved["splits"]["test"]["lpips"] is None
    assert saved["protocol"]["background"] == [0.0, 0.0, 0.0] and saved["protocol"]["fill_outside_box"]
    frame = run.data.frames("test")[0]
    with torch.no_grad():
        verts = run.avatar.body(**body_args(run.data.body_params(frame.timestep), torch.float32)).vertices[0]
    box = box_mask(verts.double().numpy(), frame.K, frame.w2c, frame.width, frame.height, 0.05)
    name = results["splits"]["test"]["per_image"][0]["image"]
    pred, _ = read_rgb(run_dir / "predictions-gauhuman" / "test" / "color" / f"{name}.png", (1.0, 1.0, 1.0))
    gt, _ = read_rgb(run_dir / "predictions-gauhuman" / "test" / "gt-color" / f"{name}.png", (1.0, 1.0, 1.0))
    assert 0 < (~box).sum() and (pred[~box] == 0).all()  # black outside the projected box
    assert (pred[box] > 0).any()  # and the render inside it
    assert gt[0, 0].tolist() == [0.0, 0.0, 0.0]  # the ground truth recomposited onto black


def test_test_time_refinement_is_reported_separately(run_dir, monkeypatch, tmp_path):
    _no_lpips_weights(monkeypatch, tmp_path)
    protocol = preset("gart", "protocol.tto.steps=2", "protocol.tto.params=[global_orient,transl]")
    results = evaluate(load_run(run_dir), run_dir, ["val", "test"], 2, False, protocol)
    assert list(results["splits"]) == ["val", "test", "test_tto"]
    tto = results["splits"]["test_tto"]
    assert tto["tto"]["steps"] == 2 and tto["tto"]["optimizer"] == "sgd" and tto["tto"]["decay_every"] == 70
    assert all(len(p["tto_loss"]) == 2 for p in tto["per_image"])
    assert "tto" not in results["splits"]["test"]
    assert json.loads((run_dir / "results-gart.json").read_text())["splits"]["test_tto"]["frames"] == 2


def test_refinement_recovers_a_translation_offset(run_dir):
    """The render at the true pose is the target; a 3.6 cm offset shrinks under Adam."""
    run = load_run(run_dir)
    frame = run.data.frames("test")[0]
    params = body_args(run.data.body_params(frame.timestep), torch.float32)
    bg = torch.ones(3)
    with torch.no_grad():
        target = run.avatar.render(run.avatar.pose(params), frame, bg).rgb
    start = {**params, "transl": params["transl"] + torch.tensor([[0.03, -0.02, 0.0]])}
    settings = TTOSettings(enabled=True, steps=8, lr=4e-3, optimizer="adam", decay_every=100, params=("transl",))
    refined, curve = refine_pose(run, frame, start, target, bg, settings)
    before = float((start["transl"] - params["transl"]).norm())
    after = float((refined["transl"] - params["transl"]).norm())
    assert after < 0.6 * before, (before, after)
    assert curve[-1] < curve[0]
    assert torch.equal(refined["global_orient"], params["global_orient"])  # only the named parameters move
    with pytest.raises(Exception, match="not body parameters of this run"):
        refine_pose(run, frame, start, target, bg, TTOSettings(params=("body_pose",)))
    # A run trained with mask-weighted, cropped losses (HUGS, GART) refines with L1 and D-SSIM.
    run.cfg["loss"] |= {"mask_normalised": True, "box_crop_pad": 20}
    _, masked_curve = refine_pose(run, frame, start, target, bg, settings)
    assert masked_curve == pytest.approx(curve)


def test_evaluation_renders_at_the_training_scale_unless_told(run_dir, tmp_path):
    from avatarkit.commands.eval import is_current
    from avatarkit.eval.evaluate import eval_scale

    assert eval_scale({"train": {"image_scale": 0.5}}, None) == 0.5 and eval_scale({"train": {"image_scale": 0.5}}, 1) == 1.0
    with pytest.raises(AvatarkitError, match=r"image_scale must be a number in \(0, 16\]"):
        eval_scale({}, 0)
    results = evaluate(load_run(run_dir), run_dir, ["val"], 1, True, Protocol(), image_scale=0.5)
    assert results["image_scale"] == 0.5
    pred, _ = read_rgb(run_dir / "predictions" / "val" / "color" / f"{results['splits']['val']['per_image'][0]['image']}.png",
                       (1.0, 1.0, 1.0))  # fmt: skip
    assert pred.shape[:2] == (32, 32)  # half of the 64² subject, which trained at full size
    assert is_current(run_dir, Protocol(), ["val"], 1, 0.5) and not is_current(run_dir, Protocol(), ["val"], 1)
    assert evaluate(load_run(run_dir), run_dir, ["val"], 1, False, Protocol())["image_scale"] == 1.0
