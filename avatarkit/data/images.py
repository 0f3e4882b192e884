"""Image and mask files: decoding to float RGB in 0..1, compositing RGBA, writing PNGs."""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from avatarkit.atomic import replacing
from avatarkit.errors import AvatarkitError


#: Largest image accepted: 2^27 pixels (16384 × 8192), 32768 a side. Sizes are read from
#: the file's header and checked before any pixel is decoded.
MAX_PIXELS = 1 << 27
MAX_SIDE = 1 << 15


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file's header, without decoding; refused past the bounds.

    Args:
        path: PNG, JPEG or any format Pillow identifies, or OpenEXR.
    """
    path = Path(path)
    if not path.is_file():
        raise AvatarkitError(f"{path}: file missing")
    try:
        size = _header_size(path)
    except AvatarkitError:
        raise
    except Exception as exc:  # unidentified or unreadable headers alike
        raise AvatarkitError(f"{path}: cannot be decoded (truncated or not an image)") from exc
    w, h = size
    if not (0 < w <= MAX_SIDE and 0 < h <= MAX_SIDE and w * h <= MAX_PIXELS):
        raise AvatarkitError(f"{path}: the header declares {w}x{h} pixels; images may have at most {MAX_PIXELS} "
                             f"pixels and {MAX_SIDE} a side")  # fmt: skip
    return size


def _header_size(path: Path) -> tuple[int, int]:
    if path.suffix.lower() == ".exr":
        import OpenEXR

        lo, hi = OpenEXR.File(str(path), header_only=True).header()["dataWindow"]
        return int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # our own bound applies below
        try:
            with Image.open(path) as im:  # reads the header only
                return im.size
        except Image.DecompressionBombError:
            # Pillow refuses to say how large; its format's own reader (what Image.open runs
            # before its check) does, so the message can name the size.
            fmt = Image.registered_extensions().get(path.suffix.lower())
            with open(path, "rb") as f:
                return Image.OPEN[fmt][0](f, str(path)).size


def _jpeg_complete(path: Path) -> bool:
    """Whether a JPEG ends with its end-of-image marker (libjpeg only warns on a cut file)."""
    with open(path, "rb") as f:
        f.seek(0, 2)
        f.seek(max(0, f.tell() - 4096))
        tail = f.read().rstrip(b"\x00")  # some writers pad after the marker
    return tail.endswith(b"\xff\xd9")


def _decode(path: Path) -> np.ndarray:
    """The file's pixels as float32 in 0..1, channels in file order. [H, W] or [H, W, C]

    The header's size is checked first; a file that then decodes to another size, or a
    JPEG cut short, is refused.
    """
    w, h = image_size(path)
    if path.suffix.lower() in (".jpg", ".jpeg") and not _jpeg_complete(path):
        raise AvatarkitError(f"{path}: cannot be decoded (truncated: the JPEG has no end-of-image marker)")
    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None:
        raise AvatarkitError(f"{path}: cannot be decoded (truncated or not an image)")
    if data.shape[:2] != (h, w):
        raise AvatarkitError(f"{path}: decodes to {data.shape[1]}x{data.shape[0]}, its header says {w}x{h}; damaged")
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
        try:
            written = cv2.imwrite(str(tmp), data)
        except cv2.error as exc:  # no writer for the suffix
            raise AvatarkitError(f"{path}: could not be written ({str(exc).strip().splitlines()[-1]})") from exc
        if not written:
            raise AvatarkitError(f"{path}: could not be written")
