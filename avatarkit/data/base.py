"""Frame records and the interface every dataset format implements.

A format lists :class:`Frame` records per split, serves per-timestep body-model
parameters in smplx argument names and loads images through a bounded cache, so
the trainer never sees how a dataset lays out its files.
"""

from __future__ import annotations

import math
import threading
from abc import ABC, abstractmethod
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from avatarkit.checks import check_intrinsics
from avatarkit.data.images import image_size, read_mask, read_rgb
from avatarkit.errors import AvatarkitError
from avatarkit.registry import Registry

SPLITS = ("train", "val", "test")


@dataclass(frozen=True, eq=False)
class Frame:
    """One image of one camera at one timestep.

    Equality and hashing are by identity: the arrays inside make field-wise
    comparison ambiguous.

    Attributes:
        image_path: the RGB or RGBA image.
        mask_path: the foreground mask, or None when the dataset has none.
        K: OpenCV intrinsics; pixel (i, j) spans [j, j+1] x [i, i+1]. [3, 3]
        w2c: OpenCV world-to-camera transform (x right, y down, z forward). [4, 4]
        width: image width in pixels.
        height: image height in pixels.
        timestep: index of the body pose, the key of ``DatasetFormat.body_params``.
        camera: camera index, stable across splits.
        split: "train", "val" or "test".
    """

    image_path: Path
    mask_path: Path | None
    K: np.ndarray
    w2c: np.ndarray
    width: int
    height: int
    timestep: int
    camera: int
    split: str


class _ImageCache:
    """Least-recently-used cache of decoded images, bounded in bytes."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self._items: OrderedDict[tuple, tuple[np.ndarray, np.ndarray | None]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()  # loaders may call from several threads

    def get(self, key: tuple) -> tuple[np.ndarray, np.ndarray | None] | None:
        with self._lock:
            item = self._items.get(key)
            if item is not None:
                self._items.move_to_end(key)
            return item

    def put(self, key: tuple, item: tuple[np.ndarray, np.ndarray | None]) -> None:
        size = sum(a.nbytes for a in item if a is not None)
        if size > self.max_bytes:
            return
        with self._lock:
            if key in self._items:
                return
            self._items[key] = item
            self._bytes += size
            while self._bytes > self.max_bytes:
                _, old = self._items.popitem(last=False)
                self._bytes -= sum(a.nbytes for a in old if a is not None)

    @property
    def nbytes(self) -> int:
        return self._bytes


def check_background(values) -> tuple[float, float, float]:
    bg = tuple(float(c) for c in values)
    if len(bg) != 3 or not all(0.0 <= c <= 1.0 for c in bg):
        raise AvatarkitError(f"data.background: {list(values)} must be 3 values in 0..1")
    return bg  # type: ignore[return-value]


class DatasetFormat(ABC):
    """A subject's frames, cameras and body parameters, built from its ``Config``.

    Subclasses call ``super().__init__(cfg)`` (which checks ``cfg.background`` and sizes
    the image cache by ``cfg.cache_mb``), fill ``self._frames`` by split and implement the
    remaining listing methods; loading, caching and validation live here.
    """

    def __init__(self, cfg: Any):
        self.cfg = cfg
        self._cache = _ImageCache(int(cfg.cache_mb * 2**20))
        self._background = check_background(cfg.background)
        self._frames: dict[str, list[Frame]] = {}

    @property
    @abstractmethod
    def body_kind(self) -> str:
        """"flame" or "smpl"."""

    @property
    @abstractmethod
    def body_model_path(self) -> Path | None:
        """The body-model file the subject was made with or ships, if any."""

    @property
    def background(self) -> tuple[float, float, float]:
        """RGB in 0..1 that RGBA images are composited onto."""
        return self._background

    def frames(self, split: str) -> list[Frame]:
        """Frames of ``split``: "train", "val" (held-out cameras) or "test" (held-out timesteps)."""
        if split not in self._frames:
            raise AvatarkitError(f"unknown split '{split}'; expected one of {list(SPLITS)}")
        return list(self._frames[split])

    @abstractmethod
    def body_params(self, timestep: int) -> dict[str, np.ndarray]:
        """Unbatched body-model arguments in smplx names for ``timestep``."""

    def timesteps(self, split: str) -> list[int]:
        """Sorted timesteps that ``split`` shows."""
        return sorted({f.timestep for f in self.frames(split)})

    def load(self, frame: Frame) -> tuple[np.ndarray, np.ndarray | None]:
        """The frame's image composited on the background, and its mask.

        Returns:
            rgb in 0..1 [H, W, 3] float32, mask in 0..1 [H, W] float32 or None.
        """
        key = (frame.image_path, frame.mask_path, self.background)
        item = self._cache.get(key)
        if item is None:
            item = self._decode(frame)
            self._cache.put(key, item)
        return item

    def _decode(self, frame: Frame) -> tuple[np.ndarray, np.ndarray | None]:
        rgb, alpha = read_rgb(frame.image_path, self.background)
        mask = read_mask(frame.mask_path) if frame.mask_path is not None else alpha
        for array in (rgb, mask):
            if array is not None:
                array.setflags(write=False)  # cached: callers must copy before editing
        return rgb, mask

    def validate(self, workers: int = 4) -> None:
        """Checks every split before training; raises AvatarkitError on the first problem.

        Every listed file must exist and decode, images must have the frame's size,
        masks the image's size, and body parameters must be finite.
        """
        frames = [f for split in SPLITS for f in self.frames(split)]
        if not self.frames("train"):
            raise AvatarkitError(f"{type(self).__name__}: the train split lists no frames")
        for f in frames:
            for path in (f.image_path, f.mask_path):
                if path is not None and not Path(path).is_file():
                    raise AvatarkitError(f"{path}: file missing (listed for {f.split} camera {f.camera} timestep {f.timestep})")
        with ThreadPoolExecutor(max(1, workers)) as pool:  # cv2 decodes without the GIL
            list(pool.map(self._check_frame, frames))
        for t in sorted({f.timestep for f in frames}):
            self._check_params(t)

    def _check_frame(self, frame: Frame) -> None:
        w, h = image_size(frame.image_path)  # from the header: a wrong size is refused before decoding
        if (w, h) != (frame.width, frame.height):
            raise AvatarkitError(f"{frame.image_path}: image is {w}x{h}, the dataset says {frame.width}x{frame.height}")
        if frame.mask_path is not None and Path(frame.mask_path).suffix != ".npy":
            mw, mh = image_size(frame.mask_path)
            if (mw, mh) != (w, h):
                raise AvatarkitError(f"{frame.mask_path}: mask is {mw}x{mh}, its image {frame.image_path.name} is {w}x{h}")
        read_rgb(frame.image_path, self.background)
        if frame.mask_path is not None:
            mask = read_mask(frame.mask_path)
            if mask.shape != (h, w):
                raise AvatarkitError(f"{frame.mask_path}: mask is {mask.shape[1]}x{mask.shape[0]}, its image {frame.image_path.name} is {w}x{h}")
        if not np.isfinite(frame.w2c).all():
            raise AvatarkitError(f"{frame.image_path}: camera extrinsics are not finite")
        check_intrinsics(frame.K, frame.width, frame.height, f"{frame.image_path} ({frame.split} camera {frame.camera})")

    def _check_params(self, timestep: int) -> None:
        for key, value in self.body_params(timestep).items():
            if not np.isfinite(value).all():
                bad = int((~np.isfinite(value)).sum())
                raise AvatarkitError(f"{self._params_source(timestep)}: '{key}' has {bad} NaN/Inf value(s)")

    def _params_source(self, timestep: int) -> str:
        """Where the parameters of ``timestep`` come from, for messages."""
        return f"body parameters of timestep {timestep}"


DATASETS: Registry[DatasetFormat] = Registry("dataset", DatasetFormat)


#: How far a camera rotation may be from orthonormal: max |RᵀR − I| (float32 files reach 1e-6).
ROTATION_TOLERANCE = 1e-3


def check_rotation(R: np.ndarray, where: str, key: str) -> None:
    """Refuses a camera rotation that shears, scales or reflects.

    Args:
        R: the 3x3 block of a camera transform. [3, 3]
        where: the file (and frame), for messages.
        key: the key it came from.
    """
    R = np.asarray(R, np.float64)
    error = float(np.abs(R.T @ R - np.eye(3)).max())
    if error > ROTATION_TOLERANCE:
        raise AvatarkitError(f"{where}: '{key}' rotation is not orthonormal (max |RᵀR − I| = {error:.3g}, tolerance "
                             f"{ROTATION_TOLERANCE:g}); expected a rigid camera transform")  # fmt: skip
    if np.linalg.det(R) < 0:
        raise AvatarkitError(f"{where}: '{key}' rotation is a reflection (determinant < 0); expected a rigid camera transform")


def fov_to_focal(angle: float, size: float) -> float:
    """Focal length in pixels of a pinhole camera with full field of view ``angle`` (radians)."""
    return 0.5 * size / math.tan(0.5 * angle)
