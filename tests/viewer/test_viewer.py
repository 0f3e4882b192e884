"""Acceptance: ``avatarkit view`` serves a page whose server-side render follows the frame slider."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
import torch

vtf = pytest.importorskip("viser.transforms", reason="the viewer needs viser (pip install -e '.[viewer]')")

from avatarkit.avatar.poses import sequence
from avatarkit.avatar.source import open_source
from avatarkit.rotations import axis_angle_to_rotmat
from avatarkit.viewer.controls import apply_controls, expression_count, joint_controls
from avatarkit.viewer.server import AvatarViewer, ViewerSettings, viewer_camera
from browser import browser_page, free_port, running_viewer, screenshot, wait_for, wait_for_screenshot

#: Where the render shows: left of the GUI panel, below the notification corner. (x, y, w, h)
REGION = {"x": 120, "y": 170, "width": 420, "height": 400}


def drawn_fraction(image: np.ndarray) -> float:
    """Share of pixels that are not the white background."""
    return float((image.min(-1) < 200).mean())


def difference(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(int) - b).mean())


def settled(page, image: np.ndarray, timeout: float = 30.0) -> np.ndarray:
    """Waits until two screenshots a second apart agree (the client's camera has settled)."""
    last = [image]

    def same() -> bool:
        time.sleep(1.0)
        now = screenshot(page, REGION)
        still = difference(now, last[0]) < 0.05
        last[0] = now
        return still

    wait_for(same, timeout)
    return last[0]


def test_view_plays_the_sequence_in_a_browser(viewer_run, chromium, tmp_path):
    port = free_port()
    with running_viewer([f"run={viewer_run}", f"port={port}", "max_size=160"], tmp_path) as (url, lines):
        assert url == f"http://127.0.0.1:{port}", lines  # localhost by default
        other = socket.gethostbyname(socket.gethostname())
        if other != "127.0.0.1":  # not reachable through another address of this machine
            with pytest.raises(OSError), socket.create_connection((other, port), timeout=2):
                pass
        with browser_page() as page:
            page.goto(url)
            drawn = wait_for_screenshot(page, REGION, lambda image: drawn_fraction(image) > 0.05)
            first = settled(page, drawn)
            slider = page.get_by_role("slider").first
            assert slider.get_attribute("aria-valuenow") == "0"
            slider.focus()
            page.keyboard.press("End")
            assert slider.get_attribute("aria-valuenow") == "3"
            moved = wait_for_screenshot(page, REGION, lambda image: difference(image, first) > 1.0)
            assert drawn_fraction(moved) > 0.05
            page.keyboard.press("Home")  # back to the first frame: the first image again
            wait_for_screenshot(page, REGION, lambda image: difference(image, first) < 0.25 * difference(moved, first))
            # Play advances the frame slider by itself.
            page.get_by_role("checkbox").first.check()
            wait_for(lambda: slider.get_attribute("aria-valuenow") != "0", timeout=30)


def test_sliders_pose_the_avatar(viewer_run):
    source = open_source(str(viewer_run))
    poses, _ = sequence(source, "all", None)
    viewer = AvatarViewer(source, poses, ViewerSettings(port=free_port()))
    try:
        start = viewer._gs.means.clone()
        viewer.rotations["jaw"][0].value = 30.0
        jaw = viewer._gs.means.clone()
        moved = (jaw - start).norm(dim=-1)
        assert 0 < int((moved > 1e-4).sum()) < len(moved)  # the jaw moves, the skull does not
        viewer.expr[0].value = 2.0
        assert not torch.equal(viewer._gs.means, jaw)
        viewer._reset()
        torch.testing.assert_close(viewer._gs.means, start)
        viewer.frame.value = 2
        assert viewer._info_text(0).startswith(f"**{poses[2].label}**")
    finally:
        viewer.stop()


def test_controls_compose_after_the_frames_rotation(viewer_run):
    source = open_source(str(viewer_run))
    body = source.avatar.body
    controls = joint_controls(body)
    assert [c.label for c in controls] == ["neck", "jaw", "leye", "reye"]
    assert expression_count(body) == body.num_expression
    args = sequence(source, "all", None)[0][0].args
    assert apply_controls(args, controls, {}, [0.0]) == args
    out = apply_controls(args, controls, {"jaw": (20.0, 0.0, 0.0)}, [0.5, -1.0], body.num_expression)
    delta = axis_angle_to_rotmat(torch.tensor([np.radians(20.0), 0, 0]).float())
    want = axis_angle_to_rotmat(args["jaw_pose"].reshape(1, 3)) @ delta
    torch.testing.assert_close(out["jaw_pose"].reshape(3, 3), want.reshape(3, 3))
    torch.testing.assert_close(out["expression"][0, :2], args["expression"][0, :2] + torch.tensor([0.5, -1.0]))
    torch.testing.assert_close(out["expression"][0, 2:], args["expression"][0, 2:])


def test_viewer_camera_follows_opencv_axes():
    # A viser camera at (0, 0, -2) looking at the origin with world +y up.
    R = np.stack([[-1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]], 1)  # columns: camera x, y (down), z (forward)
    frame = viewer_camera(vtf.SO3.from_matrix(R).wxyz, np.array([0.0, 0, -2]), np.radians(60), 800, 400, 200)
    assert (frame.width, frame.height) == (200, 100)
    project = lambda p: (frame.K @ (frame.w2c[:3, :3] @ p + frame.w2c[:3, 3]))  # noqa: E731
    centre = project(np.zeros(3))
    np.testing.assert_allclose(centre[:2] / centre[2], [100, 50], atol=1e-4)
    top = project(np.array([0.0, 2 * np.tan(np.radians(30)), 0.0]))  # the top edge of a 60° view at distance 2
    np.testing.assert_allclose(top[:2] / top[2], [100, 0], atol=1e-3)


def test_smpl_bodies_get_their_main_joints():
    from avatarkit.body_models import BODY_MODELS
    from avatarkit.data.perturbation import build_dataset
    from builders import FAST, compose_run

    data = build_dataset(compose_run(["method=gart", *FAST])["data"])
    body = BODY_MODELS.build({"name": "smpl", "model_path": str(data.body_model_path)})
    controls = joint_controls(body)
    labels = [c.label for c in controls]
    assert {"neck", "head", "left_elbow", "right_knee"} <= set(labels) and "pelvis" not in labels
    assert all(c.arg == "body_pose" and c.count == 23 and body.joint_names[c.index + 1] == c.label for c in controls)
    assert expression_count(body) == 0
    aa = torch.zeros(1, 69)
    out = apply_controls({"body_pose": aa}, controls, {"left_elbow": (0.0, 0.0, 45.0)}, [])
    R = out["body_pose"][0]  # [23, 3, 3]
    elbow = body.joint_names.index("left_elbow") - 1
    torch.testing.assert_close(R[elbow], axis_angle_to_rotmat(torch.tensor([0.0, 0.0, np.pi / 4])))
    torch.testing.assert_close(R[elbow - 1], torch.eye(3))  # the others keep the frame's rotation
    posed = body(body_pose=out["body_pose"])
    assert torch.isfinite(posed.vertices).all()


def test_a_ply_export_opens_in_the_viewer(viewer_run, tmp_path):
    """A posed PLY export, viewed static, renders like the avatar in that pose."""
    from avatarkit.export.ply import read_ply, write_ply
    from avatarkit.avatar.poses import dataset_pose
    from avatarkit.rasterizers import RASTERIZERS

    source = open_source(str(viewer_run))
    pose = dataset_pose(source, "test", None)
    gs = source.posed(pose)[1]
    write_ply(tmp_path / "pose.ply", gs, source.sh_degree)
    static = read_ply(tmp_path / "pose.ply")
    viewer = AvatarViewer(None, [], ViewerSettings(port=free_port()), static=static,
                          static_rasterizer=RASTERIZERS.build({"name": "cpu"}))  # fmt: skip
    try:
        frame = source.frames("test")[0]
        shown = viewer.render(static[0], frame).astype(np.float64) / 255
        with torch.no_grad():
            ref = source.avatar.render(gs, frame, torch.ones(3))
        mse = ((shown - ref.rgb.clamp(0, 1).numpy()) ** 2).mean()
        assert -10 * np.log10(mse) > 45  # 8-bit output
    finally:
        viewer.stop()
