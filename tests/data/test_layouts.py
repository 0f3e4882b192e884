"""Every body layout end to end: written by ``avatarkit synth``, read back, checked and trained.

The check that does not trust the writer: pose the body model with the loader's
``body_params(t)``, rasterize it with the loader's camera (the independent mesh
rasterizer), and compare the silhouette with the loader's mask. Camera conventions,
the half-pixel shift, millimetres, the z-up world, Rh/Th and undistortion all have to
be right for the two to agree.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from avatarkit.body_models import build
from avatarkit.data import DATASETS
from avatarkit.data.synth.layouts import write_layout
from avatarkit.data.synth.mesh_raster import box_downsample, rasterize, scale_intrinsics
from avatarkit.engine.trainer import Trainer
from builders import METHOD_FAST, compose_run, method_names

RES, CAMS, FRAMES = 48, 6, 8
#: Splits that fit the small subjects (the published presets ask for hundreds of frames).
SPLITS = {
    "zjumocap": {"train": {"cameras": [0, 2, 4], "frames": [0, 6, 1]}, "val": {"cameras": "others", "frames": [0, 6, 3]},
                 "test": {"cameras": "all", "frames": [6, None, 1]}},
    "colmap": {"val": {"cameras": ["cam01", "cam04"]}, "test": {"frames": [6, None, 1]}},
    "peoplesnapshot": {},
}  # fmt: skip
#: IoU of silhouettes (soft for colmap's coverage masks, of pixels covered more than half
#: for the binary ones): exact layouts agree to an edge pixel; ZJU-MoCap's
#: distort-then-undistort resampling moves a few edge pixels at 48 px.
MIN_IOU = {"peoplesnapshot": 0.97, "zjumocap": 0.9, "colmap": 0.99}


@pytest.fixture(scope="module")
def layouts(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("layouts")
    return {name: write_layout(root / name, name, seed=1, resolution=RES, n_cameras=CAMS, n_frames=FRAMES, variant="procedural")
            for name in SPLITS}  # fmt: skip


def _build(layouts, name):
    cfg = {"name": name, "root": str(layouts[name])}
    if SPLITS[name]:
        cfg["splits"] = SPLITS[name]
    return DATASETS.build(cfg)


@pytest.mark.parametrize("name", sorted(SPLITS))
def test_loaded_body_and_cameras_reproduce_the_masks(layouts, name):
    ds = _build(layouts, name)
    ds.validate()
    model = build("smpl", model_path=str(ds.body_model_path))
    faces = model.faces.numpy()
    ious = []
    for split in ("train", "val", "test"):
        for frame in ds.frames(split)[:: 3 if name != "peoplesnapshot" else 1]:
            params = {k: torch.from_numpy(v)[None] for k, v in ds.body_params(frame.timestep).items()}
            with torch.no_grad():
                vertices = model(**params).vertices[0].double().numpy()
            frags = rasterize(vertices, faces, scale_intrinsics(frame.K, 4), frame.w2c, frame.width * 4, frame.height * 4)
            coverage = box_downsample(frags.coverage[..., None], 4)[..., 0]
            _, mask = ds.load(frame)
            if name == "colmap":  # soft masks: coverage against coverage
                ious.append(np.minimum(coverage, mask).sum() / np.maximum(coverage, mask).sum())
            else:  # binary masks (InstantAvatar's 0/1, ZJU-MoCap's labels): pixels covered more than half
                a, b = coverage > 0.5, mask > 0.5
                ious.append((a & b).sum() / (a | b).sum())
    assert min(ious) > MIN_IOU[name], (name, min(ious), float(np.mean(ious)))


def test_split_sizes(layouts):
    sizes = {name: [len(_build(layouts, name).frames(s)) for s in ("train", "val", "test")] for name in SPLITS}
    assert sizes["zjumocap"] == [18, 6, 12]  # 3 cameras x 6 frames; 3 others x frames 0, 3; 6 x frames 6, 7
    assert sizes["colmap"] == [24, 12, 12]  # 4 cameras x 6; 2 held-out cameras x 6; 6 x 2
    assert sizes["peoplesnapshot"] == [6, 1, 2]  # monocular: 3/4 train, the next frame val, the rest test


def _method() -> list[str]:
    # GART reads these layouts in its own code; GaussianAvatars on SMPL where it is absent.
    if "gart" in method_names():
        return ["method=gart", *METHOD_FAST.get("gart", [])]
    return ["method=gaussianavatars", "body_model=smpl"]


@pytest.mark.parametrize("name", sorted(SPLITS))
def test_trains_from_each_format(layouts, name, tmp_path):
    overrides = [*_method(), f"data={name}", f"data.root={layouts[name]}", "debug=tiny", "train.iterations=2"]
    for split, entry in SPLITS[name].items():
        for key, value in entry.items():
            overrides.append(f"data.splits.{split}.{key}={json.dumps(value).replace(' ', '')}")
    cfg = compose_run(overrides)
    # The monocular presets train with unscaled position learning rates (one camera: extent 0);
    # colmap keeps the method's own choice.
    method_choice = compose_run(_method())["lr"]["means_scale_by_extent"]
    assert cfg["lr"]["means_scale_by_extent"] is (name == "colmap" and method_choice)
    trainer = Trainer(cfg, tmp_path)
    stats = trainer.fit()
    assert trainer.step == 2 and math.isfinite(stats["loss"])
    assert trainer.data.body_kind == "smpl"


def test_synth_command_writes_a_layout(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("HYDRA_FULL_ERROR", "AVATARKIT_DEBUG")}
    out = tmp_path / "zju"
    args = ["synth", "layout=zjumocap", f"out={out}", "resolution=16", "n_cameras=2", "n_frames=2", "variant=procedural"]
    result = subprocess.run([sys.executable, "-m", "avatarkit", *args], env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert (out / "annots.npy").is_file() and (out / "smpl_params" / "1.npy").is_file()
    written = DATASETS.build({"name": "zjumocap", "root": str(out), "splits": {"train": {"cameras": [0], "frames": [0, 2, 1]}}})
    assert len(written.frames("train")) == 2
    bad = subprocess.run([sys.executable, "-m", "avatarkit", "synth", "kind=head", "layout=zjumocap", f"out={tmp_path / 'x'}"],
                         env=env, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert bad.returncode == 2 and "use kind=body" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
