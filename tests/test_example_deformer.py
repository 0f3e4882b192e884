"""The worked example of docs/architecture.md: a deformer added in one file, registered,
and trained for a few steps. The page's code is tests/example_deformer.py, checked to be on
the page, so the page cannot describe a deformer that does not run."""

from __future__ import annotations

import math
import sys
import types
from pathlib import Path

import pytest
import torch

from avatarkit.deformers import DEFORMERS
from builders import FAST, compose_run

SOURCE = Path(__file__).with_name("example_deformer.py")
BEGIN, END = "# --- docs/architecture.md: example begins ---\n", "# --- docs/architecture.md: example ends ---\n"
EXAMPLE = SOURCE.read_text().split(BEGIN)[1].split(END)[0]


@pytest.fixture
def example(monkeypatch):
    """The example module, registered in a copy of the deformer registry for this test only."""
    monkeypatch.setattr(DEFORMERS, "_entries", dict(DEFORMERS._entries))
    module = types.ModuleType("example_deformer")
    monkeypatch.setitem(sys.modules, module.__name__, module)  # dataclasses look their module up
    exec(compile(SOURCE.read_text(), str(SOURCE), "exec", dont_inherit=True), module.__dict__)
    return module.__dict__


def test_the_example_is_the_page_and_under_40_lines():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "architecture.md").read_text()
    assert EXAMPLE.strip() in doc
    assert len([line for line in EXAMPLE.splitlines() if line.strip()]) < 40


def test_the_example_poses_the_body_and_trains(example, tmp_path):
    from avatarkit.engine.trainer import Trainer

    assert DEFORMERS.get("vertex_skinning") is example["VertexSkinning"]
    cfg = compose_run(["densifier=adc", *FAST, "train.iterations=4"])
    cfg["deformer"] = {"name": "vertex_skinning"}
    trainer = Trainer(cfg, tmp_path)
    body, avatar = trainer.avatar.body, trainer.avatar
    # A root rotation and a translation (no pose correctives): with zero offsets every Gaussian
    # sits on its vertex.
    posed = body(global_orient=torch.tensor([[0.0, 0.4, 0.2]]), transl=torch.tensor([[0.0, 0.1, 0.0]]))
    with torch.no_grad():
        torch.testing.assert_close(avatar.deform(posed).means, posed.vertices[0], atol=1e-5, rtol=0)
    stats = trainer.fit()
    assert trainer.step == 4 and math.isfinite(stats["loss"])
    assert (avatar.gaussians["means"] != 0).any(), "the offsets learned"
