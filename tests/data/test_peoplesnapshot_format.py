"""The peoplesnapshot loader on hand-built InstantAvatar-layout subjects."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from avatarkit.data import DATASETS
from avatarkit.errors import AvatarkitError

W, H = 8, 6


def _subject(root, n=8, refined=False):
    """``n`` frames; frame i's image is gray level 20 i, its SMPL thetas are i/100 everywhere."""
    root.mkdir(parents=True, exist_ok=True)
    K = np.array([[10.0, 0, 3.5], [0, 12.0, 2.5], [0, 0, 1]])  # OpenCV pixel convention
    np.savez(root / "cameras.npz", intrinsic=K, extrinsic=np.eye(4), height=H, width=W)
    (root / "images").mkdir()
    (root / "masks").mkdir()
    for i in range(n):
        cv2.imwrite(str(root / "images" / f"image_{i:04d}.png"), np.full((H, W, 3), (20 * i) % 256, np.uint8))
        mask = np.zeros((H, W), np.uint8)
        mask[2:5, 3:6] = 1  # InstantAvatar masks are 0/1
        np.save(root / "masks" / f"mask_{i:04d}.npy", mask)
    thetas = np.arange(n)[:, None] / 100.0 * np.ones((n, 72))
    np.savez(root / "poses.npz", betas=np.arange(10) / 10.0, thetas=thetas, transl=np.arange(n)[:, None] * np.ones((n, 3)))
    if refined:
        (root / "poses").mkdir()
        idx = list(range(0, 6, 1))
        np.savez(root / "poses" / "anim_nerf_train.npz", betas=np.ones((1, 10)), global_orient=np.full((len(idx), 3), 7.0),
                 body_pose=np.zeros((len(idx), 69)), transl=np.zeros((len(idx), 3)))  # fmt: skip
    return root


def _build(root, **kw):
    return DATASETS.build({"name": "peoplesnapshot", "root": str(root), **kw})


def test_camera_frames_and_default_splits(tmp_path):
    ds = _build(_subject(tmp_path / "capture"))
    # Not a published subject: first 3/4 train, the next frame val, the rest test.
    assert ds.timesteps("train") == list(range(6)) and ds.timesteps("val") == [6] and ds.timesteps("test") == [6, 7]
    f = ds.frames("train")[0]
    assert (f.width, f.height, f.camera) == (W, H, 0)
    np.testing.assert_allclose(f.K, [[10, 0, 4.0], [0, 12, 3.0], [0, 0, 1]])  # principal point + half a pixel
    # SMPL in camera coordinates (extrinsic = identity): (0.2, -0.1, 2) lands at
    # OpenCV (10 * 0.1 + 3.5, 12 * -0.05 + 2.5) = (4.5, 1.9), avatarkit (5.0, 2.4).
    uv = f.K @ (f.w2c[:3, :3] @ [0.2, -0.1, 2.0] + f.w2c[:3, 3])
    np.testing.assert_allclose(uv[:2] / uv[2], [5.0, 2.4], atol=1e-6)


def test_thetas_become_global_orient_and_body_pose(tmp_path):
    ds = _build(_subject(tmp_path / "capture"))
    p = ds.body_params(3)
    np.testing.assert_allclose(p["global_orient"], [0.03] * 3, atol=1e-7)
    np.testing.assert_allclose(p["body_pose"], np.full(69, 0.03), atol=1e-7)
    np.testing.assert_allclose(p["transl"], [3, 3, 3])
    np.testing.assert_allclose(p["betas"], np.arange(10) / 10, atol=1e-7)


def test_refined_poses_win_where_present(tmp_path):
    ds = _build(_subject(tmp_path / "capture", refined=True))
    np.testing.assert_allclose(ds.body_params(2)["global_orient"], [7, 7, 7])  # train: anim_nerf_train.npz
    np.testing.assert_allclose(ds.body_params(7)["global_orient"], [0.07] * 3, atol=1e-7)  # test: poses.npz
    assert ds._params_source(2).endswith("anim_nerf_train.npz")
    plain = _build(tmp_path / "capture", refined_poses=False)
    np.testing.assert_allclose(plain.body_params(2)["global_orient"], [0.02] * 3, atol=1e-7)


def test_masks_composite_onto_the_background(tmp_path):
    ds = _build(_subject(tmp_path / "capture"), background=[0.0, 0.0, 1.0])
    rgb, mask = ds.load(ds.frames("train")[5])
    assert mask[3, 4] == 1.0 and mask[0, 0] == 0.0
    np.testing.assert_allclose(rgb[3, 4], 100 / 255, atol=1e-6)
    np.testing.assert_allclose(rgb[0, 0], [0, 0, 1])


def test_published_subject_uses_instantavatar_ranges(tmp_path):
    """male-3-casual: train 0..455 step 4, val 456, test 456..675 step 4 (inclusive ends, as published)."""
    ds = _build(_subject(tmp_path / "male-3-casual", n=680))
    assert ds.timesteps("train") == list(range(0, 456, 4))
    assert len(ds.frames("val")) == 1 and ds.frames("val")[0].image_path.name == "image_0456.png"
    assert [f.image_path.name for f in ds.frames("test")][-1] == "image_0672.png"
    assert len(ds.frames("test")) == len(range(456, 676, 4))
    override = _build(tmp_path / "male-3-casual", splits={"train": [0, 10, 5]})
    assert override.timesteps("train") == [0, 5]


def test_counts_and_values_are_checked(tmp_path):
    root = _subject(tmp_path / "capture")
    (root / "masks" / "mask_0003.npy").unlink()
    with pytest.raises(AvatarkitError, match=r"mask_0003.npy: missing \(its image image_0003.png exists\); 7 .npy masks"):
        _build(root)
    root = _subject(tmp_path / "short")
    np.savez(root / "poses.npz", betas=np.zeros(10), thetas=np.zeros((5, 72)), transl=np.zeros((5, 3)))
    with pytest.raises(AvatarkitError, match=r"poses.npz: 'thetas' has shape \[5, 72\], expected 5 frames|poses.npz: holds 5 frames"):
        _build(root)
    root = _subject(tmp_path / "nan")
    thetas = np.zeros((8, 72))
    thetas[7, 10] = np.nan
    np.savez(root / "poses.npz", betas=np.zeros(10), thetas=thetas, transl=np.zeros((8, 3)))
    with pytest.raises(AvatarkitError, match=r"poses.npz: 'thetas' has 1 NaN/Inf"):
        _build(root)
    with pytest.raises(AvatarkitError, match="not a published subject"):
        _build(_subject(tmp_path / "named"), subject="female-9")
