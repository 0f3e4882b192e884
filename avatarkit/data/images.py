"""Image and mask files: decoding to float RGB in 0..1, compositing RGBA, writing PNGs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from avatarkit.atomic import replacing
from avatarkit.errors import AvatarkitError


def _decode(path: Path) -> np.ndarray:
    """The file's pixels as float32 in 0..1, channels in file order. [H, W] or [H, W, C]"""
    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None:
        what = "file missing" if not Path(path).is_file() else "cannot be decoded (truncated or not an image)"
        raise AvatarkitError(f"{path}: {what}")
    if data.dtype == np.uint8:
        return data.astype(np.float32) / 255.0
    if data.dtype == np.uint16:
        return data.astype(np.float32) / 65535.0
    if data.dtype in (np.float32, np.float64):
        return data.astype(np.float32)
    raise AvatarkitError(f"{path}: unsupported pixel type {data.dtype}; expected 8/16-bit or float")


def read_rgb(path: Path, background: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray | None]:
    """An image as RGB, RGBA composited onto ``background``.

    Args:
        path: PNG/JPEG/EXR file, gray, RGB or RGBA.
        background: RGB in 0..1 behind transparent pixels.

    Returns:
        rgb [H, W, 3] float32 and the alpha channel [H, W] float32 (None without one).
    """
    data = _decode(path)
    if data.ndim == 2:
        return np.repeat(data[..., None], 3, axis=-1), None
    if data.shape[-1] == 4:
        alpha = np.ascontiguousarray(data[..., 3])  # [H, W]
        rgb = data[..., 2::-1] * alpha[..., None]  # [H, W, 3]
        rgb += np.asarray(background, np.float32) * (1.0 - alpha[..., None])
        return np.clip(rgb, 0.0, 1.0), alpha
    if data.shape[-1] == 3:
        return np.ascontiguousarray(data[..., ::-1]), None
    raise AvatarkitError(f"{path}: {data.shape[-1]} channels; expected gray, RGB or RGBA")


def read_mask(path: Path) -> np.ndarray:
    """A foreground mask in 0..1; colour masks use their first channel, RGBA their alpha. [H, W]"""
    data = _decode(path)
    if data.ndim == 3:
        data = data[..., 3] if data.shape[-1] == 4 else data[..., 0]
    return np.ascontiguousarray(data)


def write_rgba(path: Path, rgba: np.ndarray) -> None:
    """Writes straight (not premultiplied) RGBA in 0..1 as an 8-bit PNG.

    Args:
        path: target file.
        rgba: colour and alpha. [H, W, 4]
    """
    data = np.round(np.clip(rgba, 0.0, 1.0) * 255.0).astype(np.uint8)  # [H, W, 4]
    _write(path, data[..., [2, 1, 0, 3]])


def write_mask(path: Path, mask: np.ndarray) -> None:
    """Writes a mask in 0..1 as an 8-bit gray PNG.

    Args:
        path: target file.
        mask: coverage. [H, W]
    """
    _write(path, np.round(np.clip(mask, 0.0, 1.0) * 255.0).astype(np.uint8))


def _write(path: Path, data: np.ndarray) -> None:
    with replacing(Path(path)) as tmp:
        if not cv2.imwrite(str(tmp), data):
            raise AvatarkitError(f"{path}: could not be written")
