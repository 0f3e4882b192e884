"""Where a capture's pictures come from: one video or image folder per camera.

``input`` is a folder holding, per camera, a video file (``cam00.mp4``) or a folder of
images (``cam00/000000.png``), named by the camera; or a single video file or image
folder, a monocular capture. Masks and background plates follow the same naming.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from avatarkit.data.images import MAX_PIXELS, MAX_SIDE, image_size
from avatarkit.errors import AvatarkitError

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _images_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


@dataclass(frozen=True)
class Source:
    """The pictures of one camera: a video file or a folder of images (sorted by name).

    Attributes:
        name: the camera's name.
        path: the video file or image folder.
    """

    name: str
    path: Path

    @property
    def is_video(self) -> bool:
        return self.path.is_file()

    def count(self) -> int:
        """Pictures the source holds (a video's header count, which may be approximate)."""
        if not self.is_video:
            return len(_images_in(self.path))
        cap = cv2.VideoCapture(str(self.path))
        try:
            if not cap.isOpened():
                raise AvatarkitError(f"{self.path}: cannot be opened as a video (OpenCV/FFmpeg)")
            return int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        finally:
            cap.release()

    def read(self, indices: list[int] | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Yields ``(index, picture)`` for the wanted indices (all when None); BGR or gray uint8."""
        wanted = None if indices is None else set(indices)
        last = None if indices is None else max(indices, default=-1)
        if not self.is_video:
            for i, path in enumerate(_images_in(self.path)):
                if last is not None and i > last:
                    return
                if wanted is None or i in wanted:
                    yield i, read_picture(path)
            return
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise AvatarkitError(f"{self.path}: cannot be opened as a video (OpenCV/FFmpeg)")
        try:
            w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            if not (0 < w <= MAX_SIDE and 0 < h <= MAX_SIDE and w * h <= MAX_PIXELS):
                raise AvatarkitError(f"{self.path}: the video declares {w}x{h} frames; pictures may have at most "
                                     f"{MAX_PIXELS} pixels and {MAX_SIDE} a side")  # fmt: skip
            i = 0
            while last is None or i <= last:
                ok, picture = cap.read()
                if not ok:
                    return
                if wanted is None or i in wanted:
                    yield i, picture
                i += 1
        finally:
            cap.release()


def read_picture(path: Path, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """An image file as uint8 BGR (or gray with ``cv2.IMREAD_GRAYSCALE``), refusing damaged
    files and, from its header, sizes past the datasets' bounds (``data/images.py``)."""
    image_size(path)  # also names a missing file
    data = cv2.imread(str(path), flags)
    if data is None:
        raise AvatarkitError(f"{path}: cannot be decoded (truncated or not an image)")
    return data


def discover(root: Path, what: str) -> list[Source]:
    """Cameras of a capture folder (or a single video/image folder), sorted by name.

    Args:
        root: a folder of per-camera videos or image folders, a video file, or one image folder.
        what: the setting's name, for messages.
    """
    root = Path(root).expanduser()
    if root.is_file():
        if root.suffix.lower() not in VIDEO_SUFFIXES:
            raise AvatarkitError(f"{what}: {root} is not a video ({', '.join(VIDEO_SUFFIXES)}) or a folder")
        return [Source(root.stem, root)]
    if not root.is_dir():
        raise AvatarkitError(f"{what}: {root} does not exist")
    if _images_in(root):
        return [Source(root.name, root)]  # one image sequence: a monocular capture
    sources = []
    for entry in sorted(root.iterdir()):
        if entry.is_dir() and _images_in(entry):
            sources.append(Source(entry.name, entry))
        elif entry.is_file() and entry.suffix.lower() in VIDEO_SUFFIXES:
            sources.append(Source(entry.stem, entry))
    if not sources:
        raise AvatarkitError(f"{what}: {root} holds no videos ({', '.join(VIDEO_SUFFIXES)}) and no image folders")
    names = [s.name for s in sources]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise AvatarkitError(f"{what}: {root} has both a video and a folder for camera(s) {dupes}")
    return sources


def plate_source(root: Path, name: str) -> Source | None:
    """The background plate of camera ``name`` in ``root``: ``<name>.<image|video>`` or ``<name>/``."""
    folder = root / name
    if folder.is_dir() and _images_in(folder):
        return Source(name, folder)
    for suffix in IMAGE_SUFFIXES:
        if (root / f"{name}{suffix}").is_file():
            return Source(name, root / f"{name}{suffix}")
    for suffix in VIDEO_SUFFIXES:
        if (root / f"{name}{suffix}").is_file():
            return Source(name, root / f"{name}{suffix}")
    return None


def read_plate(source: Source) -> list[np.ndarray]:
    """Every picture of a background plate (one image, a folder or a video), BGR uint8."""
    if source.path.is_file() and source.path.suffix.lower() in IMAGE_SUFFIXES:
        return [read_picture(source.path)]
    pictures = [p for _, p in source.read()]
    if not pictures:
        raise AvatarkitError(f"{source.path}: background plate holds no pictures")
    return pictures
