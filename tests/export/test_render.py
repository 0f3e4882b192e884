"""``avatarkit render``: EXR depth equal to the rasterizer's, videos, turntables, side by side."""

from __future__ import annotations

import math
import subprocess
import sys

import cv2
import numpy as np
import OpenEXR
import pytest
import torch

from avatarkit.data.images import read_rgb
from avatarkit.export.exr import write_depth_exr
from avatarkit.export.render import render_view, turntable, world_up
from avatarkit.avatar.poses import dataset_pose
from avatarkit.avatar.source import open_source
from tiny_avatars import psnr


@pytest.fixture(scope="module")
def source(tiny_run):
    return open_source(str(tiny_run))


def render(*args, cwd):
    proc = subprocess.run([sys.executable, "-m", "avatarkit", "render", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return proc


def rasterizer_depth(source, pose, frame):
    """Expected depth straight from the rasterizer (render_mode RGB+ED), alpha too."""
    _, gs = source.posed(pose)
    bg = torch.tensor(source.background, dtype=torch.float32)
    with torch.no_grad():
        out = source.avatar.render(gs, frame, bg, render_mode="RGB+ED")
    return out.depth[..., 0].numpy(), out.alpha[..., 0].numpy()


def read_exr(path):
    with OpenEXR.File(str(path)) as f:
        header = {k: np.array(v) if isinstance(v, np.ndarray) else v for k, v in f.header().items()}
        return header, {name: np.array(ch.pixels) for name, ch in f.channels().items()}


def test_exr_depth_reads_back_as_rendered(source, tmp_path):
    pose = dataset_pose(source, "test", None)
    frame = source.frames("test")[1]
    depth, alpha = rasterizer_depth(source, pose, frame)
    view = render_view(source, source.posed(pose)[1], frame)
    write_depth_exr(tmp_path / "d.exr", view.depth, view.alpha, view.K, view.w2c)
    header, ch = read_exr(tmp_path / "d.exr")
    assert ch["Z"].dtype == np.float32 and ch["Z"].shape == (frame.height, frame.width)
    np.testing.assert_array_equal(ch["Z"], depth)  # bit for bit
    np.testing.assert_array_equal(ch["A"], alpha)
    np.testing.assert_array_equal(header["K"], frame.K.astype(np.float64))
    np.testing.assert_array_equal(header["w2c"], frame.w2c.astype(np.float64))
    assert (header["width"], header["height"]) == (frame.width, frame.height)
    # Depth is metric: where the avatar covers the pixel it lies within the Gaussians' z range.
    _, gs = source.posed(pose)
    w2c = torch.tensor(frame.w2c, dtype=torch.float32)
    z = (gs.means @ w2c[:3, :3].T + w2c[:3, 3])[:, 2]
    covered = alpha > 0.9
    assert covered.sum() > 50
    assert z.min() - 0.05 < ch["Z"][covered].min() and ch["Z"][covered].max() < z.max() + 0.05


def test_render_command_writes_video_png_and_exr(source, tiny_run, tmp_path):
    render(f"run={tiny_run}", "split=all", "png=true", "exr=true", f"out={tmp_path}", cwd=tmp_path)
    steps = source.timesteps("all")
    video = cv2.VideoCapture(str(tmp_path / "motion_all_cam00.mp4"))
    frames = []
    while True:
        ok, image = video.read()
        if not ok:
            break
        frames.append(image[..., ::-1].astype(np.float32) / 255)
    assert len(frames) == len(steps) and video.get(cv2.CAP_PROP_FPS) == 25
    camera = source.frames("all")[0]
    for i, t in enumerate(steps):
        depth, alpha = rasterizer_depth(source, dataset_pose(source, "all", t), camera)
        _, ch = read_exr(tmp_path / "exr" / f"{i:05d}.exr")
        np.testing.assert_allclose(ch["Z"], depth, rtol=1e-6, atol=1e-6)  # another process, same float32 render
        png, png_alpha = read_rgb(tmp_path / "png" / f"{i:05d}.png", source.background)
        np.testing.assert_allclose(png_alpha, alpha, atol=0.5 / 255 + 1e-6)
        view = render_view(source, source.posed(dataset_pose(source, "all", t))[1], camera)
        assert psnr(png, np.clip(view.rgb, 0, 1)) > 45  # straight RGBA over the background is the render
        assert psnr(frames[i][: camera.height, : camera.width], png) > 28  # mp4v is lossy
    # The motion moves: consecutive frames differ.
    assert max(np.abs(a - b).mean() for a, b in zip(frames, frames[1:])) > 1e-3


def test_turntable_cameras_orbit_the_vertical_axis(source):
    frame = source.frames("train")[0]
    centre = np.array([0.01, 0.02, 0.03])
    up = world_up(source.frames("all"))
    cams = turntable(frame, centre, up, 8)
    np.testing.assert_allclose(cams[0].w2c, frame.w2c, atol=1e-6)
    eye = [-c.w2c[:3, :3].T @ c.w2c[:3, 3] for c in cams]
    radial = [(e - centre) - ((e - centre) @ up) * up for e in eye]
    heights = [(e - centre) @ up for e in eye]
    np.testing.assert_allclose([np.linalg.norm(r) for r in radial], np.linalg.norm(radial[0]), rtol=1e-6)
    np.testing.assert_allclose(heights, heights[0], atol=1e-6)
    for a, b in zip(radial, radial[1:]):
        angle = math.atan2(np.cross(a, b) @ up, a @ b)
        assert angle == pytest.approx(2 * math.pi / 8, abs=1e-6)
    # Each camera still looks at the centre the way the first did.
    first = cams[0].w2c[:3, :3] @ centre + cams[0].w2c[:3, 3]
    for c in cams[1:]:
        np.testing.assert_allclose(c.w2c[:3, :3] @ centre + c.w2c[:3, 3], first, atol=1e-6)


def test_compare_puts_ground_truth_beside_the_render(source, tiny_run, tmp_path):
    proc = render(f"run={tiny_run}", "mode=compare", "split=val", "png=true", "video=false", f"out={tmp_path}",
                  cwd=tmp_path)  # fmt: skip
    assert "PSNR against ground truth" in proc.stdout
    frames = source.frames("val")
    for i, frame in enumerate(frames):
        side, _ = read_rgb(tmp_path / "png" / f"{i:05d}.png", (0.0, 0.0, 0.0))
        assert side.shape == (frame.height, 2 * frame.width, 3)
        gt = np.asarray(source.data().load(frame)[0])
        np.testing.assert_allclose(side[:, : frame.width], gt, atol=0.5 / 255 + 1e-6)
        view = render_view(source, source.posed(dataset_pose(source, "val", frame.timestep))[1], frame)
        np.testing.assert_allclose(side[:, frame.width :], np.clip(view.rgb, 0, 1), atol=0.5 / 255 + 1e-5)
