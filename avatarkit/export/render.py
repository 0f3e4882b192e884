"""Renders an avatar for files: one view with alpha and depth, turntable cameras, MP4 videos."""

from __future__ import annotations

import dataclasses
import os
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from avatarkit.data.base import Frame
from avatarkit.avatar.avatar import scaled_camera
from avatarkit.errors import AvatarkitError
from avatarkit.avatar.source import AvatarSource
from avatarkit.gaussians import Gaussians


@dataclass
class View:
    """One rendered image and the camera that made it.

    Attributes:
        rgb: colour on the avatar's background, 0..1. [H, W, 3]
        alpha: accumulated opacity. [H, W]
        depth: expected depth along the camera's z, 0 where nothing was drawn. [H, W]
        K: intrinsics of this image size. [3, 3]
        w2c: world-to-camera transform, OpenCV axes. [4, 4]
    """

    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    w2c: np.ndarray


def render_view(source: AvatarSource, gs: Gaussians, frame: Frame, scale: float = 1.0) -> View:
    """Renders ``gs`` through ``frame``'s camera with colour, alpha and expected depth."""
    background = torch.tensor(source.background, dtype=torch.float32, device=source.avatar.device)
    with torch.no_grad():
        out = source.avatar.render(gs, frame, background, scale, render_mode="RGB+ED")
    K, w2c, _, _ = scaled_camera(frame, scale)
    as_array = lambda t: t.float().cpu().numpy()  # noqa: E731
    return View(as_array(out.rgb), as_array(out.alpha[..., 0]), as_array(out.depth[..., 0]), K, w2c)


def straight_rgba(view: View, background: tuple[float, float, float]) -> np.ndarray:
    """The render as straight (not premultiplied) RGBA: compositing it on ``background`` gives ``view.rgb``. [H, W, 4]"""
    alpha = view.alpha[..., None]
    premultiplied = view.rgb - (1 - alpha) * np.asarray(background, np.float32)
    rgb = np.where(alpha > 1e-6, premultiplied / np.maximum(alpha, 1e-6), 0.0)
    return np.concatenate([np.clip(rgb, 0, 1), alpha], -1)


def world_up(frames: list[Frame]) -> np.ndarray:
    """The scene's up direction as the cameras see it: minus their mean y axis (OpenCV y is down)."""
    ys = np.stack([f.w2c[1, :3] for f in frames])  # camera y axes in world coordinates [C, 3]
    up = -ys.mean(0)
    norm = np.linalg.norm(up)
    if norm < 1e-6:
        raise AvatarkitError("cannot tell the scene's up direction: the cameras' y axes cancel out")
    return up / norm


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix by ``angle`` radians about the unit ``axis``. [3, 3]"""
    x, y, z = axis
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def turntable(frame: Frame, centre: np.ndarray, up: np.ndarray, count: int) -> list[Frame]:
    """``count`` cameras orbiting once about the vertical axis through ``centre``.

    Each camera is ``frame``'s, carried around the axis; intrinsics and size are kept.
    """
    frames = []
    for i in range(count):
        T = np.eye(4)
        T[:3, :3] = rotation_about(up, 2 * math.pi * i / count)
        T[:3, 3] = centre - T[:3, :3] @ centre  # rotate about the axis through centre
        w2c = frame.w2c.astype(np.float64) @ np.linalg.inv(T)  # the camera moves by T
        frames.append(dataclasses.replace(frame, w2c=w2c))
    return frames


class VideoWriter:
    """An MP4 (MPEG-4 Part 2, OpenCV's ``mp4v``) written frame by frame; sizes padded to even."""

    def __init__(self, path: Path, fps: float):
        self.path, self.fps = path, fps
        self._tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp{path.suffix}")  # renamed by close()
        self._writer: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None
        self.frames = 0

    def write(self, rgb: np.ndarray) -> None:
        """Appends one frame. [H, W, 3] in 0..1"""
        image = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)[..., ::-1]  # BGR
        H, W = image.shape[:2]
        image = np.pad(image, ((0, H % 2), (0, W % 2), (0, 0)), mode="edge")
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._size = (image.shape[1], image.shape[0])
            self._writer = cv2.VideoWriter(str(self._tmp), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, self._size)
            if not self._writer.isOpened():
                raise AvatarkitError(f"{self.path}: OpenCV cannot open an MP4 writer (mp4v) here")
        if (image.shape[1], image.shape[0]) != self._size:
            raise AvatarkitError(f"{self.path}: frame size {W}x{H} differs from the video's {self._size}")
        self._writer.write(np.ascontiguousarray(image))
        self.frames += 1

    def close(self) -> None:
        """Finishes the file and puts it in place."""
        if self._writer is not None:
            self._writer.release()
            os.replace(self._tmp, self.path)
            self._writer = None

    def discard(self) -> None:
        """Drops a video that will not be finished."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        self._tmp.unlink(missing_ok=True)
