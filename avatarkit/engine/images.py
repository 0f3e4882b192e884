"""The training images on the run's device: decoded, resized to the training scale and
uploaded once where they fit, else sent each step from pinned host memory."""

from __future__ import annotations

import sys

import numpy as np
import torch
from torch import Tensor

from avatarkit.avatar.avatar import resize_image, scaled_camera
from avatarkit.data.base import DatasetFormat, Frame


class TrainingImages:
    """Ground truth and masks of the training frames, as the loss takes them.

    On the CPU each call decodes (through the dataset's own cache) and resizes, as the
    training loop always did. On another device the images at the training scale stay there
    when all of them fit in ``budget_mb``: each frame crosses the bus once, on first use.
    Above the budget every step uploads its frame from pinned memory (CUDA) instead, and
    one line says so.

    Args:
        data: the dataset the frames come from.
        frames: the training frames, in the sampler's order.
        scale: the training image scale (``train.image_scale``).
        device: the run's device.
        budget_mb: the most device memory the kept images may take (``train.device_images_mb``).
    """

    def __init__(self, data: DatasetFormat, frames: list[Frame], scale: float, device: torch.device,
                 budget_mb: float):  # fmt: skip
        self.data, self.frames, self.scale, self.device = data, frames, scale, device
        self.keep = device.type != "cpu" and self.bytes_needed() <= budget_mb * 2**20
        self.kept: dict[int, tuple[Tensor, Tensor | None]] = {}
        if device.type != "cpu" and not self.keep:
            print(f"avatarkit: the {len(frames)} training images take {self.bytes_needed() / 2**20:.0f} MB at the "
                  f"training scale, over train.device_images_mb={budget_mb:g}: each step uploads its own",
                  file=sys.stderr)  # fmt: skip

    def bytes_needed(self) -> int:
        """Device bytes of every training image and mask at the training scale (float32)."""
        total = 0
        for frame in self.frames:
            _, _, W, H = scaled_camera(frame, self.scale)
            total += W * H * 4 * 4  # RGB + mask
        return total

    def get(self, index: int) -> tuple[Tensor, Tensor | None]:
        """Frame ``index``'s image [H, W, 3] and mask [H, W, 1] (or None), on the device."""
        if index in self.kept:
            return self.kept[index]
        rgb, mask = self.data.load(self.frames[index])
        gt, fg = self._upload(rgb), None if mask is None else self._upload(mask)[..., None]
        if self.scale != 1.0:
            gt = resize_image(gt, self.scale)
            fg = None if fg is None else resize_image(fg, self.scale)
        if self.keep:
            self.kept[index] = gt, fg
        return gt, fg

    def _upload(self, array: np.ndarray) -> Tensor:
        """A decoded array on the device (copied: the dataset's cached arrays are read-only)."""
        host = torch.from_numpy(np.array(array))  # cpu: decoded on the host
        if self.device.type == "cuda" and not self.keep:
            host = host.pin_memory()  # an asynchronous copy that overlaps the step
        return host.to(self.device, non_blocking=self.device.type == "cuda")
