"""Imperfect captures and what training learns about them: fit and camera noise, per-timestep
pose refinement as each official code does it, and the per-camera calibration correction."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from avatarkit.avatar import checkpoint
from avatarkit.avatar.refinement import CameraRefinement, PoseRefinement, refined_names
from avatarkit.avatar.run import load_run
from avatarkit.data.base import Frame
from avatarkit.data.perturbation import CameraNoise, FitNoise, build_dataset, perturb_camera, perturb_params
from avatarkit.engine.trainer import Trainer
from avatarkit.errors import AvatarkitError
from avatarkit.gaussians import QuatScaleGaussians
from avatarkit.rasterizers.base import rasterize
from avatarkit.rotations import rot6d_to_rotmat, rotmat_to_6d
from builders import FAST, compose_run

SYNTH = {"name": "synth", "kind": "body", "variant": "procedural", "resolution": 64, "n_frames": 4, "n_cameras": 4}


# --- the noise ---------------------------------------------------------------------------


def test_fit_noise_has_the_stated_spread_and_depends_only_on_the_timestep():
    params = {"global_orient": np.zeros(3, np.float32), "body_pose": np.zeros(69, np.float32),
              "transl": np.zeros(3, np.float32), "betas": np.ones(10, np.float32)}  # fmt: skip
    noise = FitNoise(joint_deg=3.0, root_deg=1.5, transl_m=0.015, seed=7)
    draws = [perturb_params(params, noise, t) for t in range(400)]
    # from the identity, the composed rotation's axis-angle is the drawn one: N(0, σ²) per axis
    joints = np.degrees(np.stack([d["body_pose"] for d in draws]))
    assert abs(joints.std() - 3.0) < 0.05 and abs(joints.mean()) < 0.05
    assert abs(np.degrees(np.stack([d["global_orient"] for d in draws])).std() - 1.5) < 0.1
    assert abs(np.stack([d["transl"] for d in draws]).std() - 0.015) < 0.001
    assert all(np.array_equal(d["betas"], params["betas"]) for d in draws)  # the shape is the subject's
    again = perturb_params(dict(reversed(list(params.items()))), noise, 5)
    assert all(np.array_equal(again[k], draws[5][k]) for k in params)  # per timestep, whatever the key order
    assert not np.array_equal(perturb_params(params, dataclasses.replace(noise, seed=8), 5)["body_pose"],
                              draws[5]["body_pose"])  # fmt: skip


def test_shape_noise_is_one_draw_for_the_subject():
    params = {"global_orient": np.zeros(3, np.float32), "body_pose": np.zeros(69, np.float32),
              "betas": np.zeros(300, np.float32)}  # fmt: skip
    noise = FitNoise(betas=0.5, seed=3)
    draws = [perturb_params(params, noise, t) for t in range(5)]
    assert all(np.array_equal(d["betas"], draws[0]["betas"]) for d in draws)  # the same in every frame
    assert abs(draws[0]["betas"].std() - 0.5) < 0.06 and abs(draws[0]["betas"].mean()) < 0.08
    assert all(not d["body_pose"].any() and not d["global_orient"].any() for d in draws)  # poses untouched
    assert not np.array_equal(perturb_params(params, dataclasses.replace(noise, seed=4), 0)["betas"], draws[0]["betas"])
    with pytest.raises(AvatarkitError, match="data.fit_noise.betas"):
        FitNoise(betas=-1.0)


def test_joint_noise_is_a_local_rotation_error_of_the_stated_size():
    pose = Rotation.random(23, random_state=1).as_rotvec().reshape(-1).astype(np.float64)
    noisy = perturb_params({"body_pose": pose}, FitNoise(joint_deg=2.0), 3)["body_pose"]
    error = Rotation.from_rotvec(pose.reshape(-1, 3)).inv() * Rotation.from_rotvec(noisy.reshape(-1, 3))
    expected = np.random.default_rng([0, 3]).normal(0.0, math.radians(2.0), (23, 3))
    np.testing.assert_allclose(error.as_rotvec(), expected, atol=1e-9)


def _frame(camera: int = 0) -> Frame:
    K = np.array([[120.0, 0, 32.0], [0, 118.0, 31.0], [0, 0, 1]], np.float32)
    w2c = np.eye(4, dtype=np.float32)
    w2c[:3, :3] = Rotation.from_euler("xyz", [0.1, -0.3, 0.2]).as_matrix()
    w2c[:3, 3] = [0.1, -0.2, 3.0]
    return Frame(None, None, K, w2c, 64, 64, 0, camera, "train")  # type: ignore[arg-type]


def test_camera_noise_has_exactly_the_stated_magnitudes():
    frame = _frame()
    noisy = perturb_camera(frame, CameraNoise(principal_px=0.5, focal_rel=0.02, rotation_deg=0.3, translation_m=0.01))
    assert np.linalg.norm(noisy.K[:2, 2] - frame.K[:2, 2]) == pytest.approx(0.5, abs=1e-5)
    assert noisy.K[0, 0] / frame.K[0, 0] == pytest.approx(noisy.K[1, 1] / frame.K[1, 1], abs=1e-6)
    assert abs(noisy.K[0, 0] / frame.K[0, 0] - 1) == pytest.approx(0.02, abs=1e-6)
    turn = Rotation.from_matrix(noisy.w2c[:3, :3] @ frame.w2c[:3, :3].T).magnitude()
    assert math.degrees(turn) == pytest.approx(0.3, abs=1e-3)
    centre = lambda w2c: -w2c[:3, :3].T @ w2c[:3, 3]  # noqa: E731
    assert np.linalg.norm(centre(noisy.w2c) - centre(frame.w2c)) == pytest.approx(0.01, abs=1e-5)


def test_noise_leaves_images_and_held_out_cameras_alone():
    clean = build_dataset(SYNTH)
    noisy = build_dataset({**SYNTH, "fit_noise": {"joint_deg": 3.0}, "camera_noise": {"principal_px": 0.5}})
    train_cameras = {f.camera for f in clean.frames("train")}
    for split in ("train", "val", "test"):
        for a, b in zip(clean.frames(split), noisy.frames(split)):
            assert a.image_path == b.image_path
            assert np.array_equal(clean.load(a)[0], noisy.load(b)[0])  # the ground truth is untouched
            moved = not np.array_equal(a.K, b.K)
            assert moved == (a.camera in train_cameras), (split, a.camera)  # the physical camera carries the error
    t = clean.timesteps("test")[0]
    assert not np.array_equal(clean.body_params(t)["body_pose"], noisy.body_params(t)["body_pose"])
    assert np.array_equal(clean.body_params(t)["betas"], noisy.body_params(t)["betas"])


def test_noise_settings_are_checked():
    with pytest.raises(AvatarkitError, match="data.fit_noise: unknown key"):
        build_dataset({**SYNTH, "fit_noise": {"joints": 3}})
    with pytest.raises(AvatarkitError, match="data.camera_noise.principal_px"):
        build_dataset({**SYNTH, "camera_noise": {"principal_px": -1}})


# --- the camera correction ----------------------------------------------------------------


def _gaussians(n: int = 300) -> QuatScaleGaussians:
    g = torch.Generator().manual_seed(0)
    return QuatScaleGaussians(means=torch.randn(n, 3, generator=g) * 0.3, opacities=torch.rand(n, generator=g) * 0.8,
                              sh=torch.rand(n, 1, 3, generator=g), quats=torch.randn(n, 4, generator=g),
                              scales=torch.rand(n, 3, generator=g) * 0.05 + 0.01)  # fmt: skip


def _image(gs, frame: Frame, backend: str = "torch") -> torch.Tensor:
    shape = gs.raster_shape()
    rgb, _, _ = rasterize(gs.means, shape["quats"], shape["scales"], gs.opacities, gs.sh,
                          torch.as_tensor(frame.w2c)[None], torch.as_tensor(frame.K)[None], frame.width, frame.height,
                          sh_degree=0, covars=shape["covars"], backend=backend)  # fmt: skip
    return rgb[0]


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_corrected_gaussians_render_as_the_corrected_camera(backend):
    """The reference: the same Gaussians through the corrected intrinsics and extrinsics."""
    frame, gs = _frame(camera=2), _gaussians()
    fix = CameraRefinement([0, 2])
    with torch.no_grad():
        fix.parts["principal"][1] = torch.tensor([0.7, -0.4])
        fix.parts["focal"][1] = 0.01
        fix.parts["rotation"][1] = torch.tensor([2e-3, -1e-3, 3e-3])
        fix.parts["translation"][1] = torch.tensor([4e-3, 2e-3, -5e-3])
    with torch.no_grad():
        reference = _image(gs, fix.corrected(frame), backend)
        moved = _image(fix.correct(gs, frame), frame, backend)
    assert float((reference - _image(gs, frame, backend)).abs().max()) > 0.05  # the correction is visible
    assert float((reference - moved).abs().max()) < 2e-4
    assert fix.correct(gs, _frame(camera=5)) is gs  # a camera it does not correct


def test_the_correction_learns_a_principal_point_error():
    """Gradients reach the correction through any rasterizer: fit a known 0.6 px shift."""
    truth, gs = _frame(camera=0), _gaussians()
    reported = dataclasses.replace(truth, K=truth.K.copy())
    reported.K[0, 2] -= 0.6
    with torch.no_grad():
        target = _image(gs, truth, "cpu")
    fix = CameraRefinement([0])
    opt = torch.optim.Adam([fix.parts["principal"]], lr=0.02)
    for _ in range(80):
        opt.zero_grad()
        ((_image(fix.correct(gs, reported), reported, "cpu") - target) ** 2).mean().backward()
        opt.step()
    learned = fix.parts["principal"].detach()[0]
    assert float(learned[0]) == pytest.approx(0.6, abs=0.05) and abs(float(learned[1])) < 0.05


# --- pose refinement ----------------------------------------------------------------------


def test_6d_rotations_round_trip_and_match_the_matrix_rows():
    R = torch.as_tensor(Rotation.random(50, random_state=2).as_matrix(), dtype=torch.float64)
    d6 = rotmat_to_6d(R)
    assert torch.equal(d6[:, :3], R[:, 0]) and torch.equal(d6[:, 3:], R[:, 1])  # PyTorch3D's rows, as HUGS stores
    torch.testing.assert_close(rot6d_to_rotmat(d6), R, atol=1e-12, rtol=0)
    skewed = d6 + 0.1 * torch.randn(d6.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    out = rot6d_to_rotmat(skewed)  # Gram-Schmidt: always a rotation
    torch.testing.assert_close(out @ out.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(50, 3, 3), atol=1e-12, rtol=0)


@pytest.mark.parametrize("rotation", ["axis_angle", "6d"])
@pytest.mark.parametrize("joint", [True, False])
def test_pose_refinement_starts_at_the_given_parameters(rotation, joint):
    given = {t: {"global_orient": torch.randn(1, 3) * 0.3, "body_pose": torch.randn(1, 69) * 0.3,
                 "transl": torch.randn(1, 3), "betas": torch.randn(1, 10)} for t in (3, 5, 9)}  # fmt: skip
    poses = PoseRefinement(given, ["global_orient", "body_pose"], joint, rotation)
    table = poses.table()
    for t, p in given.items():
        for name in ("global_orient", "body_pose"):
            np.testing.assert_allclose(table[t][name], p[name][0].numpy(), atol=1e-5)
        out = poses.params(t, p)
        assert torch.equal(out["transl"], p["transl"]) and torch.equal(out["betas"], p["betas"])
        if rotation == "6d":
            assert out["body_pose"].shape == (1, 23, 3, 3)
    with pytest.raises(AvatarkitError, match="not body parameters of this dataset"):
        PoseRefinement(given, ["jaw_pose"])


def test_a_method_swapped_onto_another_body_refines_what_that_body_has():
    head = ["betas", "expression", "global_orient", "jaw_pose", "leye_pose", "neck_pose", "reye_pose", "transl"]
    gart = {"global_orient": 1e-4, "body_pose": 1e-4, "transl": 1e-4}
    assert refined_names(gart, head) == ["global_orient", "transl"]  # GART on a FLAME head
    assert refined_names(OFFICIAL["gaussianavatars"][0], ["betas", "global_orient", "body_pose", "transl"]) == [
        "global_orient", "transl"]  # GaussianAvatars on an SMPL body  fmt: skip
    with pytest.raises(AvatarkitError, match=r"names \['bodypose'\], which no body takes"):
        refined_names({"bodypose": 1e-4}, head)


#: The official refinement settings, written out from each code (docs/methods.md):
#: GART solver.py _get_pose_optimizer + profiles/people/people_2m.yaml, HUGS hugs_trimlp.py
#: setup_optimizer (its transl left out by the betas check) + cfg_files hugs_human.yaml,
#: GaussianAvatars arguments/__init__.py + flame_gaussian_model.py training_setup.
OFFICIAL = {
    "gart": ({"global_orient": 1e-4, "body_pose": 1e-4, "transl": 1e-4}, 1501, 1e-8, "axis_angle"),
    "hugs": ({"global_orient": 1e-4, "body_pose": 1e-4}, 0, 1e-15, "6d"),
    "gaussianavatars": ({"global_orient": 1e-5, "neck_pose": 1e-5, "jaw_pose": 1e-5, "leye_pose": 1e-5,
                         "reye_pose": 1e-5, "transl": 1e-6, "expression": 1e-3}, 0, 1e-15, "axis_angle"),
}


@pytest.mark.parametrize("method", ["gart", "hugs", "gaussianavatars", "gauhuman"])
def test_each_method_refines_as_its_official_code(method):
    cfg = compose_run([f"method={method}"])
    refine = cfg["train"]["refine_poses"]
    if method not in OFFICIAL:  # GauHuman learns a pose-refining MLP, no per-frame parameters
        assert refine["enabled"] is False
        return
    lr, start, eps, rotation = OFFICIAL[method]
    assert refine["enabled"] is True and refine["lr"] == lr and refine["from_step"] == start
    assert refine["eps"] == eps and refine["rotation"] == rotation and refine["joint"] is True
    assert cfg["train"]["refine_cameras"]["enabled"] is False  # none of the four has it
    assert cfg["lr"]["eps"] == (1e-8 if method == "gart" else 1e-15)  # GART's Adam takes PyTorch's default


# GaussianAvatars on the small synthetic head, refining faster than its official rates
REFINED = [*FAST, "train.iterations=6", "train.checkpoint_every=3", "data.fit_noise.joint_deg=3",
           "data.fit_noise.root_deg=2", "~train.refine_poses.lr", "+train.refine_poses.lr={global_orient: 1e-2, jaw_pose: 1e-2}",
           "train.refine_cameras.enabled=true"]  # fmt: skip


def test_refinement_waits_for_its_start_step(tmp_path):
    trainer = Trainer(compose_run([*REFINED, "train.refine_poses.from_step=3", "train.refine_cameras.from_step=4",
                                   "schedule.paper_iterations=6"]), tmp_path)  # start steps as given  fmt: skip
    start = {k: v.detach().clone() for k, v in trainer.poses.values.items()}
    for step in range(1, 6):
        trainer.train_step()
        moved = any(not torch.equal(start[k], v) for k, v in trainer.poses.values.items())
        assert moved == (step > 3), step
        assert bool(trainer.cameras.parts["principal"].abs().sum() > 0) == (step > 4), step


def test_refinement_resumes_and_reaches_eval(tmp_path):
    cfg = compose_run(REFINED)
    whole = Trainer(cfg, tmp_path / "whole")
    whole.fit()
    first = Trainer(cfg, tmp_path / "split")
    for _ in range(3):
        first.train_step()
    first.save()
    second = Trainer(cfg, tmp_path / "split")
    second.load_state(checkpoint.load(checkpoint.latest(tmp_path / "split")))
    second.fit()
    for key, value in whole.poses.values.items():
        assert torch.equal(value, second.poses.values[key]), key
    for key, value in whole.cameras.parts.items():
        assert torch.equal(value, second.cameras.parts[key]), key

    run = load_run(tmp_path / "whole")
    table = whole.poses.table()
    for t in run.data.timesteps("train"):  # training timesteps pose with what was learned
        np.testing.assert_allclose(run.body_params(t)["global_orient"], table[t]["global_orient"], atol=1e-6)
    assert any(not np.array_equal(run.body_params(t)["global_orient"], run.data.body_params(t)["global_orient"])
               for t in run.data.timesteps("train"))  # fmt: skip
    for t in run.data.timesteps("test"):  # unseen ones with the dataset's (noisy) fits
        np.testing.assert_array_equal(run.body_params(t)["global_orient"], run.data.body_params(t)["global_orient"])
    corrected = {f.camera: f for f in run.frames("train")}
    for f in run.data.frames("train"):
        np.testing.assert_allclose(corrected[f.camera].K, whole.cameras.corrected(f).K, atol=1e-6)
        assert not np.array_equal(corrected[f.camera].K, f.K)


def test_refinement_beats_the_same_run_without_it_on_noisy_fits(tmp_path):
    """GauHuman (no per-frame parameters of its own) on tracker-like fits of the small body
    (tests/engine/test_learning.py's case), with and without learned root, body pose and
    translation at rates made for 200 steps."""
    from builders import fast
    from learning_checks import novel_view_psnr

    noisy = ["method=gauhuman", *fast("gauhuman"), "train.image_scale=0.5", "train.iterations=200",
             "train.checkpoint_every=200", "data.fit_noise.joint_deg=5", "data.fit_noise.root_deg=3",
             "data.fit_noise.transl_m=0.02"]  # fmt: skip
    rates = "{global_orient: 3e-3, body_pose: 3e-3, transl: 1e-3}"
    scores = {}
    for name, extra in (("given", []), ("refined", ["train.refine_poses.enabled=true", f"+train.refine_poses.lr={rates}"])):
        Trainer(compose_run([*noisy, *extra]), tmp_path / name).fit()
        scores[name] = novel_view_psnr(tmp_path / name)
    assert scores["refined"] > scores["given"] + 0.5, scores
