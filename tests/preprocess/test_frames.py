"""``avatarkit preprocess`` frames: videos in, undistorted and resized frames with masks out."""

from __future__ import annotations

import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from avatarkit.data.colmap import read_model
from avatarkit.errors import AvatarkitError
from avatarkit.preprocess import PreprocessSettings, preprocess
from avatarkit.preprocess.masks import PlateSubtractor

W, H, N = 64, 48, 6
# Known calibration, pixel centres at +0.5 (COLMAP's convention): OpenCV's cx = 31.5.
K = np.array([[100.0, 0, 32.0], [0, 100.0, 24.0], [0, 0, 1]])


def _dot(u: float, v: float) -> np.ndarray:
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    g = np.exp(-((jj - u) ** 2 + (ii - v) ** 2) / (2 * 1.5**2))
    return np.repeat(np.round(g * 255)[..., None], 3, -1).astype(np.uint8)


def _centroid(image: np.ndarray) -> tuple[float, float]:
    g = image[..., 0].astype(np.float64) if image.ndim == 3 else image.astype(np.float64)
    g = g * (g > 25)
    jj, ii = np.meshgrid(np.arange(g.shape[1]), np.arange(g.shape[0]))
    return (g * jj).sum() / g.sum(), (g * ii).sum() / g.sum()


def _capture(tmp_path, frames=(N, N)):
    """Two cameras as lossless videos; cam00's lens has k1 = 0.5, its dot recorded where that lens puts it."""
    videos = tmp_path / "videos"
    masks = tmp_path / "masks"
    videos.mkdir()
    for c, n in enumerate(frames):
        writer = cv2.VideoWriter(str(videos / f"cam{c:02d}.avi"), cv2.VideoWriter_fourcc(*"FFV1"), 10, (W, H))
        assert writer.isOpened()
        for t in range(n):
            # Undistorted normalised (0.2, 0): recorded at 0.2 (1 + 0.5 * 0.2^2) = 0.204 -> OpenCV pixel 51.9.
            writer.write(_dot(51.9, 23.5) if c == 0 else _dot(10.0 + t, 20.0))
        writer.release()
        (masks / f"cam{c:02d}").mkdir(parents=True)
        for t in range(n):
            m = np.zeros((H, W), np.uint8)
            m[10:30, 20 + t : 40 + t] = 255
            cv2.imwrite(str(masks / f"cam{c:02d}" / f"{t:04d}.png"), m)
    w2c = np.stack([np.eye(4), np.eye(4)])
    w2c[1, 0, 3] = 0.5
    np.savez(tmp_path / "calibration.npz", names=np.array(["cam00", "cam01"]), K=np.stack([K, K]), w2c=w2c,
             dist=np.array([[0.5, 0, 0, 0], [0, 0, 0, 0]]))  # fmt: skip
    return videos, masks


def test_video_frames_undistorted_resized_with_masks(tmp_path):
    videos, masks = _capture(tmp_path)
    out = preprocess(PreprocessSettings(input=str(videos), out=str(tmp_path / "out"), masks=str(masks),
                                        cameras=str(tmp_path / "calibration.npz"), every=2, resize=0.5))  # fmt: skip
    for cam in ("cam00", "cam01"):
        assert sorted(p.name for p in (out / "images" / cam).iterdir()) == ["000000.png", "000001.png", "000002.png"]
        assert sorted(p.name for p in (out / "masks" / cam).iterdir()) == ["000000.png", "000001.png", "000002.png"]
    cams = read_model(out / "sparse" / "0")
    assert (cams["cam00"].width, cams["cam00"].height) == (W // 2, H // 2)
    np.testing.assert_allclose(cams["cam00"].K, [[50, 0, 16], [0, 50, 12], [0, 0, 1]])  # K rows scaled exactly
    assert not cams["cam00"].dist.any()  # written undistorted: a pinhole model
    np.testing.assert_allclose(cams["cam01"].w2c[0, 3], 0.5)
    # Undistorted, the dot sits at OpenCV (31.5 + 20, 23.5) = (51.5, 23.5), avatarkit (52, 24);
    # halved (52, 24) / 2 = (26, 12), OpenCV (25.5, 11.5).
    image = cv2.imread(str(out / "images" / "cam00" / "000000.png"))
    u, v = _centroid(image)
    assert u == pytest.approx(25.5, abs=0.15) and v == pytest.approx(11.5, abs=0.15)
    # cam01 has no distortion: kept frame 2 is video frame 4, its dot at OpenCV 14: (14.5 / 2) - 0.5 = 6.75.
    u, _ = _centroid(cv2.imread(str(out / "images" / "cam01" / "000002.png")))
    assert u == pytest.approx(6.75, abs=0.15)
    mask = cv2.imread(str(out / "masks" / "cam01" / "000001.png"), cv2.IMREAD_GRAYSCALE)  # user mask 2, halved
    assert mask.shape == (H // 2, W // 2) and mask[10, 12] == 255 and mask[10, 10] == 0


def test_command_line_and_bad_inputs_write_nothing(tmp_path):
    videos, masks = _capture(tmp_path, frames=(N, N - 2))
    env = {k: v for k, v in os.environ.items() if k not in ("HYDRA_FULL_ERROR", "AVATARKIT_DEBUG")}
    out = tmp_path / "out"
    args = [f"input={videos}", f"out={out}", f"cameras={tmp_path / 'calibration.npz'}"]
    result = subprocess.run([sys.executable, "-m", "avatarkit", "preprocess", *args], env=env, capture_output=True,
                            text=True, timeout=300)  # fmt: skip
    assert result.returncode == 2, result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert "different frame counts" in last and "'cam01': 4" in last, result.stderr
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]
    settings = dict(input=str(videos), out=str(tmp_path / "o2"), cameras=str(tmp_path / "calibration.npz"))
    with pytest.raises(AvatarkitError, match="monocular capture; give its calibration"):
        preprocess(PreprocessSettings(input=str(videos / "cam00.avi"), out=str(tmp_path / "o3")))
    (tmp_path / "plates").mkdir()
    cv2.imwrite(str(tmp_path / "plates" / "cam00.png"), np.zeros((H, W, 3), np.uint8))
    with pytest.raises(AvatarkitError, match=r"has no plate for camera\(s\) \['cam01'\]"):
        preprocess(PreprocessSettings(**settings, background=str(tmp_path / "plates")))
    (tmp_path / "o2").mkdir()
    (tmp_path / "o2" / "keep.txt").write_text("x")
    with pytest.raises(AvatarkitError, match="exists and is not empty"):
        preprocess(PreprocessSettings(**settings))
    with pytest.raises(AvatarkitError, match="resize must be a number"):
        preprocess(PreprocessSettings(**{**settings, "out": str(tmp_path / "o4")}, resize=0))
    assert (tmp_path / "o2" / "keep.txt").read_text() == "x"


def test_background_subtraction_finds_the_subject():
    rng = np.random.default_rng(0)
    plate = (rng.uniform(0, 255, (H, W, 3))).astype(np.uint8)
    plate = cv2.GaussianBlur(plate, (5, 5), 0)
    frame = plate.copy()
    truth = np.zeros((H, W), bool)
    truth[12:36, 20:44] = True
    truth[20:28, 28:36] = False  # a hole the cleanup must not fill: it shows the plate... but is enclosed
    frame[truth] = (rng.uniform(0, 255, (truth.sum(), 3))).astype(np.uint8)
    frame[12:36, 20:44][~truth[12:36, 20:44]] = plate[12:36, 20:44][~truth[12:36, 20:44]]
    noisy = np.clip(frame.astype(np.int16) + rng.integers(-2, 3, frame.shape), 0, 255).astype(np.uint8)
    mask = PlateSubtractor([plate])(noisy) > 0.5
    outer = np.zeros((H, W), bool)
    outer[12:36, 20:44] = True
    # Enclosed background is filled (a subject has no see-through holes); nothing outside is kept.
    iou = (mask & outer).sum() / (mask | outer).sum()
    assert iou > 0.95, iou
