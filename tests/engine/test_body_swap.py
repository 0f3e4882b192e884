"""Every method trains on its native body model, on Anny and on a learned cage.

Each method's config picks its data (a synthetic FLAME head or SMPL body); its native
body model is ``auto``, that data's own. ``anny`` takes the data's FLAME/SMPL parameters
(``params: auto``) and the cage wraps the data's own body model (``source: auto``), so
``method=<m> body_model=<b>`` needs no other setting. New methods are picked up from
``conf/method/``.
"""

from __future__ import annotations

import math

import pytest
import torch

from avatarkit.avatar.run import load_run
from avatarkit.engine.trainer import Trainer
from builders import FAST, compose_run, method_names

BODY_MODELS = ["native", "anny", "cage"]
#: Deformer sizes shrunk for a two-step run, where the method has them (HUGS starts
#: from 110k Gaussians; a 256² triplane prefit takes a minute on two cores).
TINY_DEFORMER = {"init_count": 0}
TINY_WEIGHTS = {"triplane": {"resolution": 32, "prefit_steps": 2}, "voxel": {"resolution": 16}}


def tiny_run(method: str, body: str) -> dict:
    overrides = [f"method={method}", *FAST, "train.iterations=2"]
    if body != "native":
        overrides.append(f"body_model={body}")
    if body == "cage":
        overrides.append("body_model.num_vertices=128")
    cfg = compose_run(overrides)
    deformer = cfg["deformer"]
    deformer.update({k: v for k, v in TINY_DEFORMER.items() if k in deformer})
    if "weights" in deformer:
        deformer["weights"].update(TINY_WEIGHTS.get(deformer["weights"]["name"], {}))
    return cfg


@pytest.mark.parametrize("body", BODY_MODELS)
@pytest.mark.parametrize("method", method_names())
def test_method_trains_on_body_model(method, body, tmp_path):
    if body == "anny":
        pytest.importorskip("anny")
    cfg = tiny_run(method, body)
    trainer = Trainer(cfg, tmp_path)
    model, kind = trainer.avatar.body, trainer.data.body_kind
    # native: body_model=auto, the data's own model, recorded by name in the run's config
    assert model.registry_name == (kind if body == "native" else body) == trainer.cfg["body_model"]["name"]
    if body == "anny":  # driven by the dataset's own parameters, in its layout
        assert model.params == kind and model.num_joints == {"flame": 5, "smpl": 24}[kind]
    if body == "cage":
        assert model.source.registry_name == kind
    stats = trainer.fit()
    assert trainer.step == 2 and math.isfinite(stats["loss"])
    assert (tmp_path / "checkpoints" / "step-0000002.pt").is_file()
    if body != "native":  # the run rebuilds from its saved config and poses the same Gaussians
        loaded = load_run(tmp_path)
        t = trainer.data.timesteps("train")[0]
        params = trainer.body_params[t]
        with torch.no_grad():
            expected = trainer.avatar.pose(params).means
            torch.testing.assert_close(loaded.avatar.pose(params).means, expected, atol=1e-5, rtol=0)
