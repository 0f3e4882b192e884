"""Pinhole camera rigs around a synthetic subject, in OpenCV conventions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_UP = np.array([0.0, 1.0, 0.0])  # body models are y-up and face +z


@dataclass
class Rig:
    """Cameras of one subject.

    Attributes:
        K: intrinsics per camera. [C, 3, 3]
        w2c: OpenCV world-to-camera per camera. [C, 4, 4]
        val: indices of the held-out (novel-view) cameras.
    """

    K: np.ndarray
    w2c: np.ndarray
    val: list[int]

    @property
    def train(self) -> list[int]:
        return [c for c in range(len(self.K)) if c not in self.val]


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """OpenCV world-to-camera of a camera at ``eye`` looking at ``target``, y-up world. [4, 4]"""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, _UP)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)  # points down in the image, as OpenCV's y does
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ eye
    return w2c


def held_out(n_cameras: int) -> list[int]:
    """Interior cameras kept for the novel-view split: about one in five, at least one."""
    if n_cameras < 2:
        return []
    n_val = max(1, round(n_cameras / 5))
    return sorted({int(round(i)) for i in np.linspace(1, n_cameras - 2, n_val + 2)[1:-1]})


def make_rig(kind: str, centre: np.ndarray, radius: float, n_cameras: int, resolution: int) -> Rig:
    """A ring of cameras at two alternating heights, all framing the subject.

    The head is seen over a frontal 200-degree arc (as capture domes see faces), the
    body from all around.

    Args:
        kind: "head" or "body".
        centre: point the cameras look at. [3]
        radius: radius of a sphere around ``centre`` holding the subject in every frame.
        n_cameras: number of cameras.
        resolution: image width and height.
    """
    distance = 0.6 if kind == "head" else 3.2
    if kind == "head":
        azimuths = np.linspace(-100, 100, n_cameras) if n_cameras > 1 else np.zeros(1)
        elevations = np.where(np.arange(n_cameras) % 2 == 0, 12.0, -6.0)
    else:
        azimuths = np.arange(n_cameras) * 360.0 / n_cameras
        elevations = np.where(np.arange(n_cameras) % 2 == 0, 8.0, 22.0)
    # The bounding sphere fills 90% of the image's half-width.
    focal = 0.5 * resolution * np.sqrt(distance**2 - radius**2) / (radius / 0.9)
    K = np.array([[focal, 0, resolution / 2], [0, focal, resolution / 2], [0, 0, 1]])
    w2c = []
    for az, el in zip(np.radians(azimuths), np.radians(elevations)):
        direction = np.array([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)])
        w2c.append(look_at(centre + distance * direction, centre))
    return Rig(K=np.repeat(K[None], n_cameras, 0), w2c=np.stack(w2c), val=held_out(n_cameras))
