"""Foreground masks from a background plate: OpenCV background subtraction plus cleanup.

The camera's background model (MOG2) is learnt from its plate (the empty scene, one
picture or several); each frame is then compared against it without learning. The raw
foreground is cleaned as capture pipelines usually do: a median filter, a closing that
bridges gaps where the subject's colour is close to the background's, hole filling,
and only connected components of a meaningful size kept.
"""

from __future__ import annotations

import cv2
import numpy as np


class PlateSubtractor:
    """Foreground of frames against a background plate.

    Args:
        plate: pictures of the empty scene, BGR uint8. [N][H, W, 3]
        threshold: MOG2's squared Mahalanobis distance for "foreground" (OpenCV's ``varThreshold``).
        min_area: components smaller than this share of the image are dropped.
    """

    def __init__(self, plate: list[np.ndarray], threshold: float = 16.0, min_area: float = 0.002):
        self.shape = plate[0].shape
        self.model = cv2.createBackgroundSubtractorMOG2(history=max(len(plate), 1), varThreshold=float(threshold),
                                                        detectShadows=False)  # fmt: skip
        # A single plate gives no variance to learn; the initial variance covers sensor noise.
        for _ in range(max(1, 3 // len(plate))):
            for picture in plate:
                self.model.apply(picture, learningRate=-1)
        self.min_area = min_area

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        """The frame's foreground, 0 or 1. [H, W] float32"""
        raw = self.model.apply(frame, learningRate=0)  # [H, W] 0/255
        return clean_mask(raw > 127, self.min_area)


def clean_mask(foreground: np.ndarray, min_area: float = 0.002) -> np.ndarray:
    """Median filter, closing, hole filling and small-component removal. [H, W] bool -> float32"""
    h, w = foreground.shape
    size = max(3, (int(0.01 * max(h, w)) // 2) * 2 + 1)  # about 1% of the image, odd
    mask = cv2.medianBlur(foreground.astype(np.uint8) * 255, 5 if min(h, w) >= 16 else 3)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    # Holes: background regions that do not reach the image border (flooded from a padded frame).
    flood = np.pad(mask, 1)
    cv2.floodFill(flood, None, (0, 0), 255)
    mask = mask | (255 - flood[1:-1, 1:-1])
    count, labels, stats, _ = cv2.connectedComponentsWithStats((mask > 0).astype(np.uint8), connectivity=8)
    keep = np.zeros(count, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area * h * w
    return keep[labels].astype(np.float32)
