"""Every method config composes and trains two steps on CPU; a short run learns the subject."""

from __future__ import annotations

import json
import math

import pytest

from avatarkit.avatar.run import load_run
from avatarkit.engine.trainer import Trainer
from avatarkit.eval.evaluate import evaluate
from builders import FAST, compose_run, fast, method_names


@pytest.mark.parametrize("method", method_names())
def test_method_composes_and_trains_two_steps(method, tmp_path):
    cfg = compose_run([f"method={method}", *fast(method), "train.iterations=2"])
    assert cfg["method_name"] == method
    trainer = Trainer(cfg, tmp_path)
    stats = trainer.fit()
    assert trainer.step == 2 and math.isfinite(stats["loss"])
    assert (tmp_path / "checkpoints" / "step-0000002.pt").is_file()
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 1


def test_command_line_groups_swap_parts(tmp_path):
    cfg = compose_run(["method=gaussianavatars", "densifier=adc", "rasterizer=torch", *FAST])
    assert cfg["densifier"]["name"] == "adc" and cfg["rasterizer"]["name"] == "torch"
    assert cfg["deformer"]["name"] == "triangle_binding"


def test_short_run_beats_the_untrained_baseline(tmp_path):
    """300 steps on a 64² head must clear the untrained render by a wide margin (measured: 16 → 22 dB)."""
    cfg = compose_run([
        "method=gaussianavatars", "data.variant=procedural", "data.resolution=64", "data.n_frames=4",
        "train.iterations=300", "train.preview_every=0", "train.log_every=50",
    ])  # fmt: skip
    trainer = Trainer(cfg, tmp_path)
    trainer.save()  # the untrained avatar, step 0
    untrained = evaluate(load_run(tmp_path), tmp_path, ["val"], 0, write_images=False)["splits"]["val"]["psnr"]
    trainer.fit()
    results = evaluate(load_run(tmp_path), tmp_path, ["val", "test"], 0, write_images=False)
    trained = results["splits"]["val"]["psnr"]
    assert trained > untrained + 4.0, (untrained, trained)
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["splits"]["val"]["psnr"] == pytest.approx(trained)
    assert saved["checkpoint_step"] == 300


def test_gaussianavatars_trains_on_a_learned_cage(tmp_path):
    """The cage's offsets are trained with the avatar: they move after a few steps."""
    cfg = compose_run(["method=gaussianavatars", "body_model=cage", "body_model.num_vertices=128", *FAST,
                       "train.iterations=3"])  # fmt: skip
    trainer = Trainer(cfg, tmp_path)
    offsets = trainer.avatar.body.offsets
    assert any(g["name"] == "deformer.body.offsets" for g in trainer.optimizer.param_groups)
    trainer.fit()
    assert offsets.abs().sum() > 0
