"""What the photographed formats share: masks of several kinds, undistortion, compositing.

PeopleSnapshot, ZJU-MoCap and COLMAP captures are photographs on a real background with
a separate foreground mask, taken by cameras that may have lens distortion. Their
images are decoded here: undistorted with OpenCV when a camera has distortion
coefficients, then composited onto the dataset's background through the mask, so that
every format hands the trainer the same kind of image.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from avatarkit.data.base import DatasetFormat, Frame
from avatarkit.data.images import image_size, read_mask, read_rgb
from avatarkit.safe_io.npyfiles import load_npy
from avatarkit.errors import AvatarkitError

#: OpenCV puts the centre of pixel (0, 0) at (0, 0); avatarkit (like COLMAP) at (0.5, 0.5).
OPENCV_TO_PIXEL_CENTRES = 0.5


def opencv_to_avatarkit_K(K: np.ndarray) -> np.ndarray:
    """Intrinsics from an OpenCV calibration in avatarkit's pixel convention (principal point + 0.5). [3, 3]"""
    out = np.array(K, np.float64)
    out[0, 2] += OPENCV_TO_PIXEL_CENTRES
    out[1, 2] += OPENCV_TO_PIXEL_CENTRES
    return out


def avatarkit_to_opencv_K(K: np.ndarray) -> np.ndarray:
    """Inverse of :func:`opencv_to_avatarkit_K`. [3, 3]"""
    out = np.array(K, np.float64)
    out[0, 2] -= OPENCV_TO_PIXEL_CENTRES
    out[1, 2] -= OPENCV_TO_PIXEL_CENTRES
    return out


@dataclass(frozen=True)
class Lens:
    """A camera's distortion, for undistorting its images.

    Attributes:
        K: intrinsics in OpenCV's pixel convention. [3, 3]
        dist: OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...]). [N]
    """

    K: np.ndarray
    dist: np.ndarray

    @property
    def is_identity(self) -> bool:
        return not np.any(self.dist)


def read_mask_file(path: Path, rule: str) -> np.ndarray:
    """A foreground mask in 0..1 from a PNG/JPEG or a ``.npy`` array. [H, W] float32

    Args:
        path: the mask file.
        rule: ``"soft"`` keeps gray levels as coverage (``/255`` for 8-bit files);
            ``"nonzero"`` makes every non-zero value foreground, as ZJU-MoCap's label
            masks (``mask_cihp`` holds part labels) are meant.
    """
    if Path(path).suffix == ".npy":
        raw = load_npy(path)
        if not isinstance(raw, np.ndarray) or raw.dtype.kind not in "biuf":
            raise AvatarkitError(f"{path}: expected a numeric mask array, found {type(raw).__name__}")
        if raw.ndim == 3 and raw.shape[-1] == 1:
            raw = raw[..., 0]
        if raw.ndim != 2:
            raise AvatarkitError(f"{path}: mask array has shape {list(raw.shape)}, expected [H, W]")
        mask = raw.astype(np.float32)
        if raw.dtype.kind in "iu" and raw.size and raw.max() > 1:
            mask /= 255.0  # 0/255 masks; InstantAvatar's are 0/1
        if not np.isfinite(mask).all():
            raise AvatarkitError(f"{path}: mask holds NaN/Inf values")
    else:
        mask = read_mask(path)
    if rule == "nonzero":
        return (mask > 0).astype(np.float32)
    return np.clip(mask, 0.0, 1.0).astype(np.float32)


class CapturedFormat(DatasetFormat):
    """A dataset of photographs with masks; subclasses give each frame's lens.

    The config has ``root``, ``background`` and ``cache_mb``. Subclasses set ``mask_rule``
    and ``composite``, fill ``self._frames`` per split and implement :meth:`lens`. Every
    captured format carries SMPL parameters.
    """

    mask_rule = "soft"
    #: Put the subject onto ``background`` through the mask (photographs have a real one).
    composite = True

    def __init__(self, cfg: Any):
        super().__init__(cfg)
        self.root = Path(cfg.root).expanduser()

    @property
    def body_kind(self) -> str:
        return "smpl"

    def lens(self, frame: Frame) -> Lens | None:
        """The frame's distortion, None when its image needs no undistortion."""
        return None

    def _read_raw(self, frame: Frame) -> tuple[np.ndarray, np.ndarray | None]:
        """Image (composited if RGBA) and mask, as stored. [H, W, 3], [H, W] or None"""
        rgb, alpha = read_rgb(frame.image_path, self.background)
        mask = read_mask_file(frame.mask_path, self.mask_rule) if frame.mask_path is not None else alpha
        return rgb, mask

    def _decode(self, frame: Frame) -> tuple[np.ndarray, np.ndarray | None]:
        rgb, mask = self._read_raw(frame)
        lens = self.lens(frame)
        if lens is not None and not lens.is_identity:
            # The same K before and after: the undistorted image keeps the pinhole K that
            # the frame lists, as official loaders do (cv2.undistort(img, K, D)).
            rgb = cv2.undistort(rgb, lens.K, lens.dist)
            if mask is not None:
                mask = np.clip(cv2.undistort(mask, lens.K, lens.dist), 0.0, 1.0)
        if mask is not None and self.composite:
            bg = np.asarray(self.background, np.float32)
            rgb = rgb * mask[..., None] + bg * (1.0 - mask[..., None])
        rgb = np.ascontiguousarray(rgb, np.float32)
        rgb.setflags(write=False)  # cached: callers must copy before editing
        if mask is not None:
            mask = np.ascontiguousarray(mask, np.float32)
            mask.setflags(write=False)
        return rgb, mask

    def _check_frame(self, frame: Frame) -> None:
        w, h = image_size(frame.image_path)  # from the header: a wrong size is refused before decoding
        if (w, h) != (frame.width, frame.height):
            raise AvatarkitError(f"{frame.image_path}: image is {w}x{h}, the dataset says {frame.width}x{frame.height}")
        rgb, mask = self._read_raw(frame)
        h, w = rgb.shape[:2]
        if (w, h) != (frame.width, frame.height):
            raise AvatarkitError(f"{frame.image_path}: image is {w}x{h}, the dataset says {frame.width}x{frame.height}")
        if mask is not None and mask.shape != (h, w):
            found = f"{mask.shape[1]}x{mask.shape[0]}"
            raise AvatarkitError(f"{frame.mask_path}: mask is {found}, its image {frame.image_path.name} is {w}x{h}")
        if not (np.isfinite(frame.K).all() and np.isfinite(frame.w2c).all()):
            raise AvatarkitError(f"{frame.image_path}: camera intrinsics or extrinsics are not finite")


def readonly(a: np.ndarray) -> np.ndarray:
    """``a`` as float32, marked read-only: frames are shared records."""
    a = np.array(a, np.float32)
    a.setflags(write=False)
    return a



