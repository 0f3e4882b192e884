"""The zjumocap loader on a hand-built subject whose numbers are worked out below."""

from __future__ import annotations

import math
import os

import cv2
import numpy as np
import pytest
import torch

from avatarkit.body_models import build
from avatarkit.data import DATASETS
from avatarkit.safe_io.npyfiles import load_npy, save_pickled_npy
from avatarkit.data.smpl_params import pelvis_joint, smplx_to_zju, zju_to_smplx
from avatarkit.errors import AvatarkitError
from tiny_smpl import write_tiny_smpl

W, H = 64, 48
# OpenCV intrinsics: the centre of pixel (0, 0) at (0, 0).
K_CV = np.array([[100.0, 0.0, 31.5], [0.0, 100.0, 23.5], [0.0, 0.0, 1.0]])


def _subject(root, n_frames=3, distortion=(0.0, 0.0, 0.0, 0.0, 0.0), mask_dir="mask_cihp", params_dir="params"):
    """Two cameras; camera 0 at the origin looking down +z from 2 m back, camera 1 turned 90 degrees."""
    R0 = np.eye(3) + 1e-4 * np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 0]])  # stored at low precision
    R1 = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    cams = {"K": [K_CV, K_CV], "R": [R0, R1], "T": [np.array([[0.0], [0.0], [2000.0]]), np.array([[0.0], [0.0], [3000.0]])],
            "D": [np.array(distortion).reshape(5, 1)] * 2}  # fmt: skip
    ims = [{"ims": [f"Camera_B{c + 1}/{t:06d}.jpg" for c in range(2)]} for t in range(n_frames)]
    save_pickled_npy(root / "annots.npy", {"cams": cams, "ims": ims})
    for t in range(n_frames):
        for c in range(2):
            image = np.full((H, W, 3), 40 * (t % 6 + 1), np.uint8)
            (root / f"Camera_B{c + 1}").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / ims[t]["ims"][c]), image)
            labels = np.zeros((H, W), np.uint8)
            labels[10:20, 5:15] = 3  # a part label, not 255: still foreground
            (root / mask_dir / f"Camera_B{c + 1}").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / mask_dir / f"Camera_B{c + 1}" / f"{t:06d}.png"), labels)
        params = {"Rh": np.array([[0.0, 0.0, math.pi / 2]]), "Th": np.array([[0.0, 0.0, 1.0 + t]]),
                  "poses": np.zeros((1, 72)), "shapes": np.array([[0.2, 0.0]])}  # fmt: skip
        save_pickled_npy(root / params_dir / f"{t}.npy", params)
    write_tiny_smpl(root / "body_model" / "smpl.npz")
    return root


def _build(root, **kw):
    splits = {"train": {"cameras": [0], "frames": [0, 2, 1]}, "val": {"cameras": "others", "frames": [0, 2, 1]},
              "test": {"cameras": "all", "frames": [2, None, 1]}}  # fmt: skip
    return DATASETS.build({"name": "zjumocap", "root": str(root), "splits": splits, **kw})


def test_camera_projects_a_known_point_to_a_known_pixel(tmp_path):
    ds = _build(_subject(tmp_path))
    f = ds.frames("train")[0]
    # x_cam = R x + T/1000: world (0.1, -0.05, 0) is (0.1, -0.05, 2) in camera 0 (R ~ I).
    # OpenCV pixel (100 * 0.05 + 31.5, 100 * -0.025 + 23.5) = (36.5, 21.0); avatarkit adds half a pixel.
    cam = f.w2c @ np.array([0.1, -0.05, 0.0, 1.0])
    uv = (f.K @ cam[:3])[:2] / cam[2]
    np.testing.assert_allclose(uv, [37.0, 21.5], atol=2e-3)
    np.testing.assert_allclose(f.w2c[:3, 3], [0, 0, 2], atol=1e-7)  # millimetres to metres
    # The low-precision R became a rotation.
    np.testing.assert_allclose(f.w2c[:3, :3] @ f.w2c[:3, :3].T, np.eye(3), atol=1e-6)
    # Camera 1 (val) is turned: world +x is its depth axis.
    v = ds.frames("val")[0]
    assert v.camera == 1 and (f.width, f.height) == (W, H)
    np.testing.assert_allclose((v.w2c @ [1.0, 0, 0, 1])[:3], [0, 0, 4.0], atol=1e-6)
    # The same projection by OpenCV, in its own pixel convention.
    ref, _ = cv2.projectPoints(np.array([[0.1, -0.05, 0.0]]), cv2.Rodrigues(f.w2c[:3, :3].astype(np.float64))[0],
                               f.w2c[:3, 3].astype(np.float64), K_CV, None)  # fmt: skip
    np.testing.assert_allclose(ref.reshape(2) + 0.5, uv, atol=1e-4)


def test_rh_th_become_smplx_arguments_exactly(tmp_path):
    """Rh = 90 degrees about z, Th = (0, 0, 1), betas (0.2, 0): pelvis (0.5, 0.2, 0).

    ZJU: vertex 0 at (1, 0, 0) goes to R (1, 0, 0) + Th = (0, 1, 1). smplx rotates about the
    pelvis, so transl = Th + R j0 - j0 = (0, 0, 1) + (-0.2, 0.5, 0) - (0.5, 0.2, 0) = (-0.7, 0.3, 1).
    """
    root = _subject(tmp_path)
    ds = _build(root)
    p = ds.body_params(0)
    np.testing.assert_allclose(p["global_orient"], [0, 0, math.pi / 2], atol=1e-6)
    np.testing.assert_allclose(p["transl"], [-0.7, 0.3, 1.0], atol=1e-6)
    np.testing.assert_allclose(p["betas"], [0.2, 0.0])
    assert p["body_pose"].shape == (69,) and not p["body_pose"].any()
    model = build("smpl", model_path=str(root / "body_model" / "smpl.npz"), num_betas=2)
    with torch.no_grad():
        v = model(**{k: torch.from_numpy(a)[None] for k, a in p.items()}).vertices[0].double().numpy()
    np.testing.assert_allclose(v[0], [0.0, 1.0, 1.0], atol=1e-6)
    # And every vertex is R (v_shaped) + Th, the ZJU placement.
    shaped = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.5, 0.2, 0]])
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(v, shaped @ Rz.T + [0, 0, 1], atol=1e-6)
    assert ds.body_params(1)["transl"][2] == pytest.approx(2.0)


def test_conversion_round_trip_with_nonzero_root_and_real_shape(tmp_path):
    """A root rotation inside ``poses`` composes with Rh; the inverse recovers Rh, Th."""
    path = write_tiny_smpl(tmp_path / "smpl.npz")
    j0 = pelvis_joint(path, np.array([-0.4, 0.3]))
    np.testing.assert_allclose(j0, [0.5, -0.4, 0.0])
    rng = np.random.default_rng(0)
    Rh, Th, pose = rng.normal(size=3), rng.normal(size=3), np.concatenate([np.zeros(3), rng.normal(size=69)])
    p = zju_to_smplx(Rh, Th, pose, np.array([-0.4, 0.3]), j0)
    back = smplx_to_zju({k: v.astype(np.float64) for k, v in p.items()}, j0)
    np.testing.assert_allclose(back["Rh"][0], Rh, atol=1e-5)
    np.testing.assert_allclose(back["Th"][0], Th, atol=1e-5)
    # R(Rh) R(root): a root of 90 degrees about x after Rh of 90 degrees about z is 120 degrees about (1,1,1).
    q = zju_to_smplx(np.array([0, 0, math.pi / 2]), np.zeros(3), np.r_[math.pi / 2, 0, 0, np.zeros(69)], np.zeros(2), j0)
    np.testing.assert_allclose(q["global_orient"], 2 * math.pi / 3 / math.sqrt(3) * np.ones(3), atol=1e-6)


def test_masks_labels_are_foreground_and_images_composite(tmp_path):
    ds = _build(_subject(tmp_path), background=[0.0, 1.0, 0.0])
    f = ds.frames("train")[0]
    assert f.mask_path.parent.parent.name == "mask_cihp" and f.mask_path.suffix == ".png"
    rgb, mask = ds.load(f)
    assert mask[15, 10] == 1.0 and mask[0, 0] == 0.0
    np.testing.assert_allclose(rgb[15, 10], 40 / 255, atol=1e-6)
    np.testing.assert_allclose(rgb[0, 0], [0, 1, 0])


def test_undistortion_moves_a_dot_where_the_lens_model_says(tmp_path):
    """k1 = 0.5: an undistorted normalised point (0.2, 0) is recorded at 0.2 (1 + 0.5 * 0.04) = 0.204,
    pixel 31.5 + 20.4 = 51.9; after undistortion its centroid must sit at 31.5 + 20 = 51.5 (OpenCV)."""
    root = _subject(tmp_path, distortion=(0.5, 0.0, 0.0, 0.0, 0.0))
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    dot = np.exp(-((jj - 51.9) ** 2 + (ii - 23.5) ** 2) / (2 * 1.2**2))
    cv2.imwrite(str(root / "Camera_B1" / "000000.jpg"), np.repeat(np.round(dot * 255)[..., None], 3, -1).astype(np.uint8))
    ds = _build(root, background=[0.0, 0.0, 0.0])
    f = ds.frames("train")[0]
    mask_file = f.mask_path
    cv2.imwrite(str(mask_file), np.full((H, W), 1, np.uint8))
    rgb, _ = ds.load(f)
    weight = rgb[..., 0] * (rgb[..., 0] > 0.1)
    centre = (weight * jj).sum() / weight.sum(), (weight * ii).sum() / weight.sum()
    assert centre[0] == pytest.approx(51.5, abs=0.1) and centre[1] == pytest.approx(23.5, abs=0.1)
    raw = DATASETS.build({"name": "zjumocap", "root": str(root), "undistort": False,
                          "splits": {"train": {"cameras": [0], "frames": [0, 1, 1]}}}).load(f)[0]  # fmt: skip
    w = raw[..., 0] * (raw[..., 0] > 0.1)
    assert (w * jj).sum() / w.sum() == pytest.approx(51.9, abs=0.1)


def test_protocol_presets(tmp_path):
    root = _subject(tmp_path, n_frames=12)
    # refine: train camera 4 -- the hand subject has two cameras, so the preset is refused by name.
    with pytest.raises(AvatarkitError, match="no camera 4"):
        DATASETS.build({"name": "zjumocap", "root": str(root)})
    arah = DATASETS.build({"name": "zjumocap", "root": str(root), "protocol": "arah"})
    assert {f.camera for f in arah.frames("train")} == {0} and arah.timesteps("train") == list(range(12))
    assert arah.timesteps("val") == [0] and {f.camera for f in arah.frames("val")} == {1}
    assert arah.frames("test") == []  # frames 570 on: none in 12
    # Refine's frame rule, camera overridden: 0, 5, 10 train; val every 30th of them.
    refine = DATASETS.build({"name": "zjumocap", "root": str(root), "splits": {"train": {"cameras": [1]}}})
    assert refine.timesteps("train") == [0, 5, 10] and refine.timesteps("val") == [0]


def test_camera_count_not_matching_image_lists_is_named(tmp_path):
    root = _subject(tmp_path)
    annots = load_npy(root / "annots.npy")
    annots["ims"][1]["ims"] = annots["ims"][1]["ims"][:1]
    save_pickled_npy(root / "annots.npy", annots)
    with pytest.raises(AvatarkitError, match=r"annots.npy: ims\[1\] lists 1 images, cams lists 2 cameras"):
        _build(root)


def test_pickled_code_is_refused(tmp_path):
    root = _subject(tmp_path)

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {tmp_path / 'ran'}",))

    np.save(root / "params" / "0.npy", np.array({"Rh": Payload()}, dtype=object), allow_pickle=True)
    with pytest.raises(AvatarkitError, match="refused to load class"):
        _build(root).body_params(0)
    assert not (tmp_path / "ran").exists()


def test_smpl_params_folder_and_mask_folder_are_found(tmp_path):
    root = _subject(tmp_path, mask_dir="mask", params_dir="smpl_params")
    ds = _build(root)
    assert ds.frames("train")[0].mask_path.parent.parent.name == "mask"
    assert "smpl_params" in ds._params_source(0)
    ds.validate()


@pytest.mark.parametrize("listed", ["../Camera_B1/000000.jpg", "/etc/passwd", "Camera_B1/../../x.jpg"])
def test_image_paths_leading_outside_the_root_are_refused(tmp_path, listed):
    root = _subject(tmp_path / "subject")
    annots = load_npy(root / "annots.npy")
    annots["ims"][0]["ims"][0] = listed
    save_pickled_npy(root / "annots.npy", annots)
    with pytest.raises(AvatarkitError, match=r"annots.npy: ims\[0\]: 'ims' is .*(leads outside|absolute path)"):
        _build(root)
