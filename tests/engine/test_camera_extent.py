"""The scene radius that position learning rates and densifier thresholds are relative to."""

from pathlib import Path

import numpy as np
import pytest

from avatarkit.data.base import Frame
from avatarkit.avatar.avatar import camera_extent


def frame_at(centre):
    w2c = np.eye(4)
    w2c[:3, 3] = -np.asarray(centre, dtype=float)  # identity rotation: t = -R·c
    return Frame(Path("x.png"), None, np.eye(3), w2c, 8, 8, 0, 0, "train")


def test_radius_is_1_1_times_the_largest_distance_from_the_mean_centre():
    frames = [frame_at([0, 0, 2]), frame_at([0, 0, -2]), frame_at([2, 0, 0])]
    mean = np.array([2 / 3, 0, 0])
    expected = 1.1 * max(np.linalg.norm(np.array(c) - mean) for c in ([0, 0, 2], [0, 0, -2], [2, 0, 0]))
    assert camera_extent(frames) == pytest.approx(expected)


def test_a_single_camera_gives_radius_one():
    assert camera_extent([frame_at([0, 1, 3])]) == 1.0
    assert camera_extent([frame_at([0, 1, 3]), frame_at([0, 1, 3])]) == 1.0
