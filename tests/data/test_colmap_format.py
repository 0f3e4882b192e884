"""The colmap loader on a hand-written COLMAP text model (the classic 3.x layout)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from avatarkit.data import DATASETS
from avatarkit.data.colmap import camera_name, read_model
from avatarkit.errors import AvatarkitError

W, H = 8, 6
S = math.sqrt(0.5)


def _capture(root, frames=("000000", "000001"), model_1="OPENCV 8 6 10 10 4 3 0.1 0 0 0"):
    (root / "sparse" / "0").mkdir(parents=True)
    (root / "sparse" / "0" / "cameras.txt").write_text(f"# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]\n1 PINHOLE 8 6 10 11 4 3\n2 {model_1}\n")
    # cam00: 90 degrees about +y (qw = qy = sqrt(1/2)), t = (0, 0, 3); cam01: identity, t = (0.1, 0, 2).
    (root / "sparse" / "0" / "images.txt").write_text(
        "# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME\n"
        f"1 {S} 0 {S} 0 0 0 3 1 cam00.png\n\n"
        "2 1 0 0 0 0.1 0 2 2 cam01/000000.png\n\n"
    )
    (root / "sparse" / "0" / "points3D.txt").write_text("")
    for cam in ("cam00", "cam01"):
        for t, stem in enumerate(frames):
            (root / "images" / cam).mkdir(parents=True, exist_ok=True)
            (root / "masks" / cam).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / "images" / cam / f"{stem}.png"), np.full((H, W, 3), 50 + t, np.uint8))
            mask = np.zeros((H, W), np.uint8)
            mask[1:4, 2:6] = 255
            cv2.imwrite(str(root / "masks" / cam / f"{stem}.png"), mask)
    n = len(frames)
    np.savez(root / "smpl_params.npz", betas=np.arange(10.0), global_orient=np.arange(3 * n).reshape(n, 3),
             body_pose=np.zeros((n, 69)), transl=np.ones((n, 3)))  # fmt: skip
    return root


def _build(root, **kw):
    return DATASETS.build({"name": "colmap", "root": str(root), **kw})


def test_known_camera_projects_a_known_point(tmp_path):
    ds = _build(_capture(tmp_path))
    f = next(f for f in ds.frames("train") if f.camera == 0)
    # R_y(90) (-1, 0.2, 0.5) + (0, 0, 3) = (0.5, 0.2, 4); COLMAP's pixel centres are at +0.5,
    # as avatarkit's: u = 10 * 0.5 / 4 + 4 = 5.25, v = 11 * 0.2 / 4 + 3 = 3.55.
    cam = f.w2c @ np.array([-1.0, 0.2, 0.5, 1.0])
    np.testing.assert_allclose(cam[:3], [0.5, 0.2, 4.0], atol=1e-6)
    uv = (f.K @ cam[:3])[:2] / cam[2]
    np.testing.assert_allclose(uv, [5.25, 3.55], atol=1e-6)
    assert (f.width, f.height) == (W, H) and ds.camera_names == ["cam00", "cam01"]


def test_names_frames_params_and_lens(tmp_path):
    ds = _build(_capture(tmp_path))
    assert camera_name("cam00.png") == "cam00" and camera_name("rig/cam07/000123.jpg") == "cam07"
    assert len(ds.frames("train")) == 4 and ds.timesteps("train") == [0, 1]
    np.testing.assert_allclose(ds.body_params(1)["global_orient"], [3, 4, 5])
    np.testing.assert_allclose(ds.body_params(0)["betas"], np.arange(10.0))
    lens = ds.lens(next(f for f in ds.frames("train") if f.camera == 1))
    np.testing.assert_allclose(lens.K[0], [10, 0, 3.5])  # OpenCV convention for cv2.undistort
    np.testing.assert_allclose(lens.dist, [0.1, 0, 0, 0])
    assert ds.lens(ds.frames("train")[0]).is_identity
    rgb, mask = ds.load(ds.frames("train")[0])
    assert mask[2, 3] == 1.0 and mask[0, 0] == 0.0
    np.testing.assert_allclose(rgb[0, 0], [1, 1, 1])  # composited on the white background
    ds.validate()


def test_splits_hold_out_cameras_and_frames(tmp_path):
    ds = _build(_capture(tmp_path, frames=("a", "b", "c")),
                splits={"val": {"cameras": ["cam01"]}, "test": {"frames": [2, None, 1]}})  # fmt: skip
    assert {f.camera for f in ds.frames("train")} == {0} and ds.timesteps("train") == [0, 1]
    assert {f.camera for f in ds.frames("val")} == {1} and ds.timesteps("val") == [0, 1]
    assert ds.timesteps("test") == [2] and len(ds.frames("test")) == 2
    with pytest.raises(AvatarkitError, match="no camera 'cam09'"):
        _build(tmp_path, splits={"val": {"cameras": ["cam09"]}})


def test_layout_problems_are_named(tmp_path):
    root = _capture(tmp_path / "a")
    cv2.imwrite(str(root / "images" / "cam01" / "000002.png"), np.zeros((H, W, 3), np.uint8))
    with pytest.raises(AvatarkitError, match=r"images/cam01/000002.png: no such frame in .*images/cam00; every camera"):
        _build(root)
    root = _capture(tmp_path / "b")
    (root / "images" / "cam05").mkdir()
    with pytest.raises(AvatarkitError, match=r"\['cam05'\] have no camera in the COLMAP model"):
        _build(root)
    root = _capture(tmp_path / "c")
    np.savez(root / "smpl_params.npz", betas=np.zeros(10), global_orient=np.zeros((3, 3)), body_pose=np.zeros((3, 69)),
             transl=np.zeros((3, 3)))  # fmt: skip
    with pytest.raises(AvatarkitError, match=r"smpl_params.npz: 'global_orient' has shape \[3, 3\], expected 2 frames"):
        _build(root)
    root = _capture(tmp_path / "d", model_1="SIMPLE_RADIAL_FISHEYE 8 6 10 4 3 0.1")
    with pytest.raises(AvatarkitError, match="camera model SIMPLE_RADIAL_FISHEYE is not supported"):
        read_model(root / "sparse" / "0")
    with pytest.raises(AvatarkitError, match="not a readable COLMAP model"):
        _build(tmp_path / "a", model="images")
    root = _capture(tmp_path / "e")  # the image's folder names the camera's frames folder
    images = root / "sparse" / "0" / "images.txt"
    images.write_text(images.read_text().replace("cam01/000000.png", "cam01/../000000.png"))
    with pytest.raises(AvatarkitError, match=r"image 'cam01/../000000.png': its folder '..' is not a camera name"):
        _build(root)


def _binary_model(folder, keypoints: int, track: int):
    """A one-camera, one-image, one-point COLMAP 3.x binary model whose image declares
    ``keypoints`` 2D points and whose point declares ``track`` track elements, none stored."""
    import struct

    folder.mkdir(parents=True)
    camera = struct.pack("<iiQQ4d", 1, 1, W, H, 10, 11, 4, 3)  # PINHOLE
    (folder / "cameras.bin").write_bytes(struct.pack("<Q", 1) + camera)
    image = struct.pack("<I4d3dI", 1, 1, 0, 0, 0, 0, 0, 2, 1) + b"cam00.png\0" + struct.pack("<Q", keypoints)
    (folder / "images.bin").write_bytes(struct.pack("<Q", 1) + image)
    point = struct.pack("<Q3d3Bd", 1, 0, 0, 0, 1, 2, 3, 0.1) + struct.pack("<Q", track)
    (folder / "points3D.bin").write_bytes(struct.pack("<Q", 1) + point)
    return folder


@pytest.mark.parametrize("keypoints,track", [(10**8, 0), (0, 10**9), (10**12, 0)])
def test_declared_counts_past_the_files_are_refused(tmp_path, keypoints, track):
    """pycolmap trusts the counts in binary files: a 200-byte model declaring 10^9 track
    elements took 15.6 GB before failing, and 10^8 keypoints loaded at 5.7 GB. The
    reader's memory is now bounded by the model's size."""
    assert read_model(_binary_model(tmp_path / "ok", 0, 0))["cam00"].width == W
    with pytest.raises(AvatarkitError, match=r"bad: the COLMAP model \[cameras.bin, images.bin, points3D.bin\] declares "
                                             r"more than its files hold \(reading it needed over 2048 MiB"):  # fmt: skip
        read_model(_binary_model(tmp_path / "bad", keypoints, track))
