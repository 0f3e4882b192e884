"""``avatarkit preprocess`` recovers a synthetic rig's cameras; failures name the images.

The rig: 12 cameras around a synthetic body at 3.2 m, two heights, 320 px, filmed in a
textured room; calibrated on a calibration object, as rigs are. Acceptance: after a
similarity alignment every camera's rotation is within 0.5 degrees and its centre
within 1 % of the rig radius. The gauge rule is checked too: without alignment the
world is the synthetic one (y up, +z towards cam00), moved to the point the rig looks at.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from avatarkit.data import DATASETS
from avatarkit.data.colmap import read_model
from avatarkit.data.smpl_params import transform_smpl
from avatarkit.data.synth.layouts import write_layout
from avatarkit.engine.trainer import Trainer
from avatarkit.errors import AvatarkitError
from avatarkit.preprocess import PreprocessSettings, preprocess
from builders import compose_run

RIG_RADIUS = 3.2  # the synthetic body rig's camera distance


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    return write_layout(tmp_path_factory.mktemp("capture") / "raw", "capture", seed=0, resolution=320, n_cameras=12,
                        n_frames=2, variant="procedural")  # fmt: skip


@pytest.fixture(scope="module")
def calibrated(capture, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("calibrated") / "capture"
    return preprocess(PreprocessSettings(input=str(capture / "frames"), out=str(out), background=str(capture / "background"),
                                         calibration_images=str(capture / "calibration"), single_camera=True,
                                         rig_radius=RIG_RADIUS))  # fmt: skip


def umeyama(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising |s R source + t - target|^2 (Umeyama 1991). [N, 3] x 2"""
    mu_s, mu_t = source.mean(0), target.mean(0)
    S, T = source - mu_s, target - mu_t
    U, D, Vt = np.linalg.svd(T.T @ S / len(S))
    sign = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ sign @ Vt
    s = float((D * np.diag(sign)).sum() / ((S**2).sum() / len(S)))
    return s, R, mu_t - s * R @ mu_s


def _angle(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _cameras(capture, calibrated):
    truth = np.load(capture / "ground_truth.npz")
    names = [str(n) for n in truth["names"]]
    found = read_model(calibrated / "sparse" / "0")
    assert sorted(found) == names
    est = np.stack([found[n].w2c for n in names])
    centres = lambda w2c: -np.einsum("cji,cj->ci", w2c[:, :3, :3], w2c[:, :3, 3])  # noqa: E731
    return names, truth, found, est, centres(est), centres(truth["w2c"])


def test_recovers_every_camera(capture, calibrated):
    names, truth, found, est, c_est, c_true = _cameras(capture, calibrated)
    s, R, t = umeyama(c_est, c_true)
    centre_err = np.linalg.norm(s * c_est @ R.T + t - c_true, axis=1) / RIG_RADIUS
    rot_err = [_angle(est[i][:3, :3] @ R.T @ truth["w2c"][i][:3, :3].T) for i in range(len(names))]
    assert centre_err.max() < 0.01, centre_err
    assert max(rot_err) < 0.5, rot_err
    focal = np.array([found[n].K[0, 0] for n in names])
    np.testing.assert_allclose(focal, truth["K"][:, 0, 0], rtol=0.01)
    # The gauge rule: y up, +z towards cam00, metric scale from rig_radius, origin at the look-at point.
    assert abs(s - 1) < 0.01 and _angle(R) < 0.5
    look_at = c_true + RIG_RADIUS * np.stack([truth["w2c"][i][2, :3] for i in range(len(names))])  # centre + distance * axis
    np.testing.assert_allclose(t, look_at.mean(0), atol=0.01 * RIG_RADIUS)


def test_writes_frames_and_background_subtraction_masks(capture, calibrated):
    truth = np.load(capture / "ground_truth.npz")
    for i, name in enumerate(truth["names"]):
        assert sorted(p.name for p in (calibrated / "images" / name).iterdir()) == ["000000.png", "000001.png"]
        mask = cv2.imread(str(calibrated / "masks" / name / "000000.png"), cv2.IMREAD_GRAYSCALE) > 127
        alpha = truth["alpha"][i] > 0.5
        iou = (mask & alpha).sum() / (mask | alpha).sum()
        assert iou > 0.85, (name, iou)
    assert not list(calibrated.parent.glob(".*tmp*"))


def test_trains_on_the_preprocessed_capture(capture, calibrated, tmp_path):
    """The user's tracker would fit SMPL in the calibrated world; here the truth is moved there."""
    root = Path(shutil.copytree(calibrated, tmp_path / "capture"))
    shutil.copytree(capture / "body_model", root / "body_model")
    names, truth, _, est, c_est, c_true = _cameras(capture, calibrated)
    s, R, t = umeyama(c_true, c_est)  # synthetic world -> calibrated world (s ~ 1)
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    params = dict(np.load(capture / "smpl_params.npz"))
    from avatarkit.data.smpl_params import pelvis_joint

    pelvis = pelvis_joint(root / "body_model" / "smpl.npz", params["betas"])
    moved = [transform_smpl({"betas": params["betas"], **{k: params[k][i] for k in ("global_orient", "body_pose", "transl")}},
                            M, pelvis) for i in range(len(params["transl"]))]  # fmt: skip
    np.savez(root / "smpl_params.npz", betas=params["betas"],
             **{k: np.stack([m[k] for m in moved]) for k in ("global_orient", "body_pose", "transl")})  # fmt: skip
    ds = DATASETS.build({"name": "colmap", "root": str(root)})
    ds.validate()
    cfg = compose_run(["method=gaussianavatars", "body_model=smpl", "data=colmap", f"data.root={root}", "debug=tiny",
                       "train.iterations=2", "data.splits.val.cameras=[cam03]"])  # fmt: skip
    trainer = Trainer(cfg, tmp_path / "run")
    assert trainer.fit()["loss"] > 0 and trainer.step == 2


def test_failing_calibration_names_the_images_and_why(capture, tmp_path):
    pictures = tmp_path / "calibration"
    pictures.mkdir()
    for i in range(3):
        shutil.copy(capture / "calibration" / f"cam{i:02d}.png", pictures / f"cam{i:02d}.png")
    cv2.imwrite(str(pictures / "cam03.png"), np.full((320, 320, 3), 128, np.uint8))  # a lens cap: no texture
    frames = tmp_path / "frames"
    for i in range(4):
        shutil.copytree(capture / "frames" / f"cam{i:02d}", frames / f"cam{i:02d}")
    out = tmp_path / "out"
    with pytest.raises(AvatarkitError) as info:
        preprocess(PreprocessSettings(input=str(frames), out=str(out), calibration_images=str(pictures), single_camera=True))
    message = str(info.value)
    assert "registered" in message and "of 4 cameras" in message, message
    assert "cam03.png: only 0 SIFT features" in message, message
    assert "\n" not in message
    assert not out.exists() and not list(tmp_path.glob(".out.tmp*"))
    # Allowing one camera to fail keeps the rest: cam03's frames are left out of the layout.
    done = preprocess(PreprocessSettings(input=str(frames), out=str(out), calibration_images=str(pictures),
                                         single_camera=True, min_registered=3))  # fmt: skip
    assert sorted(read_model(done / "sparse" / "0")) == ["cam00", "cam01", "cam02"]
    assert sorted(p.name for p in (done / "images").iterdir()) == ["cam00", "cam01", "cam02"]
