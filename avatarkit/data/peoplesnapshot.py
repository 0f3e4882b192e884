"""The ``peoplesnapshot`` format: PeopleSnapshot as InstantAvatar preprocesses it, read unchanged.

One camera films a person turning in place. ``cameras.npz`` holds the camera,
``images/*.png`` and ``masks/*.npy`` the frames (sorted by name, frame ``i`` is the
``i``-th of each), ``poses.npz`` the SMPL fit of every frame and, optionally,
``poses/anim_nerf_{split}.npz`` the refined fit of each split's frames. Splits are
InstantAvatar's published frame ranges per subject (see docs/data.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from avatarkit.data.base import DATASETS, SPLITS, Frame, check_rotation
from avatarkit.data.captured import CapturedFormat, opencv_to_avatarkit_K, readonly
from avatarkit.data.nersemble import find_body_model
from avatarkit.safe_io.npyfiles import load_npz
from avatarkit.data.smpl_params import numeric, per_frame, shape_vector, smpl_record
from avatarkit.data.splits import frame_slice
from avatarkit.errors import AvatarkitError

#: InstantAvatar's frame ranges (confs/dataset/peoplesnapshot/*.yaml), written as Python
#: slices: its inclusive ``end`` is ``stop - 1`` here. ``val`` is one held-out frame.
SUBJECT_SPLITS: dict[str, dict[str, list[int]]] = {
    "female-3-casual": {"train": [0, 446, 4], "val": [446, 447, 4], "test": [446, 648, 4]},
    "female-4-casual": {"train": [0, 336, 4], "val": [335, 336, 4], "test": [335, 524, 4]},
    "female-4-sport": {"train": [1, 337, 4], "val": [336, 337, 8], "test": [336, 525, 4]},
    "male-2-casual": {"train": [1, 456, 4], "val": [455, 456, 8], "test": [1, 456, 20]},
    "male-2-sport": {"train": [1, 456, 4], "val": [455, 456, 8], "test": [1, 456, 20]},
    "male-3-casual": {"train": [0, 456, 4], "val": [456, 457, 4], "test": [456, 676, 4]},
    "male-3-sport": {"train": [1, 231, 2], "val": [230, 231, 6], "test": [230, 461, 6]},
    "male-4-casual": {"train": [0, 660, 6], "val": [660, 661, 6], "test": [660, 873, 6]},
}


def default_splits(n_frames: int) -> dict[str, list[int]]:
    """Splits of a capture that is not a published subject: the first three quarters train,
    the next frame val, the rest test (InstantAvatar's pattern)."""
    cut = max(1, (3 * n_frames) // 4) if n_frames > 1 else n_frames
    return {"train": [0, cut, 1], "val": [cut, cut + 1, 1], "test": [cut, None, 1]}


@DATASETS.register("peoplesnapshot")
class PeopleSnapshotFormat(CapturedFormat):
    """Monocular video with a per-frame SMPL fit, in InstantAvatar's PeopleSnapshot layout."""

    mask_rule = "soft"

    @dataclass
    class Config:
        """Settings of the ``peoplesnapshot`` format.

        Attributes:
            root: the subject folder holding ``cameras.npz``.
            subject: published subject whose frame ranges to use; ``auto`` takes the
                root folder's name when it is one, else :func:`default_splits`.
            splits: per-split ``[start, stop, step]`` laid over the subject's ranges.
            refined_poses: read ``poses/anim_nerf_{split}.npz`` where present (as GART
                and InstantAvatar do); ``poses.npz`` otherwise.
            background: RGB in 0..1 the subject is composited onto.
            cache_mb: bound of the decoded-image cache, in MiB.
        """

        root: str = ""
        subject: str = "auto"
        splits: dict[str, Any] = field(default_factory=dict)
        refined_poses: bool = True
        background: tuple[float, float, float] = (1.0, 1.0, 1.0)
        cache_mb: float = 512.0

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        camera_file = self.root / "cameras.npz"
        if not camera_file.is_file():
            raise AvatarkitError(f"{camera_file}: missing; 'data.root' must name a PeopleSnapshot subject (InstantAvatar layout)")
        K, w2c, width, height = _read_camera(camera_file)
        images = sorted((self.root / "images").glob("*.png"))
        masks = sorted((self.root / "masks").glob("*.npy"))
        if not images:
            raise AvatarkitError(f"{self.root / 'images'}: no .png frames")
        if len(masks) != len(images):
            raise AvatarkitError(_unpaired(images, masks, self.root))
        ranges = self._ranges(cfg, len(images))
        self._params: dict[int, dict[str, np.ndarray]] = {}
        self._sources: dict[int, str] = {}
        shift = 0
        for split in SPLITS:
            indices = frame_slice(ranges[split], len(images), f"data.splits.{split}")
            params, source = self._split_params(split, indices, ranges[split])
            clash = any(i in self._params and not _same(self._params[i], p) for i, p in zip(indices, params))
            shift = len(images) * (SPLITS.index(split)) if clash else 0
            frames = []
            for i, p in zip(indices, params):
                t = i + shift  # a frame two refined files fit differently appears twice
                self._params.setdefault(t, p)
                self._sources.setdefault(t, source)
                frames.append(Frame(image_path=images[i], mask_path=masks[i], K=K, w2c=w2c, width=width,
                                    height=height, timestep=t, camera=0, split=split))  # fmt: skip
            self._frames[split] = frames

    def _ranges(self, cfg: Config, n_images: int) -> dict[str, Any]:
        name = self.root.name if cfg.subject == "auto" else cfg.subject
        if name in SUBJECT_SPLITS:
            ranges = dict(SUBJECT_SPLITS[name])
        elif cfg.subject == "auto":
            ranges = default_splits(n_images)
        else:
            raise AvatarkitError(
                f"data.subject '{cfg.subject}': not a published subject; expected 'auto' or one of {sorted(SUBJECT_SPLITS)}"
            )
        for split, value in (cfg.splits or {}).items():
            if split not in SPLITS:
                raise AvatarkitError(f"data.splits: unknown split '{split}'; expected {list(SPLITS)}")
            if value is not None:  # null: the subject's range
                ranges[split] = value
        return ranges

    def _split_params(self, split: str, indices: list[int], spec: Any) -> tuple[list[dict], str]:
        """Per-frame parameters of a split from its refined file, or sliced from poses.npz."""
        refined = self.root / "poses" / f"anim_nerf_{split}.npz"
        if self.cfg.refined_poses and refined.is_file() and indices:
            seq = _read_poses(refined, len(indices))
            return [{k: v[j] if v.ndim == 2 else v for k, v in seq.items()} for j in range(len(indices))], str(refined)
        path = self.root / "poses.npz"
        if not indices:
            return [], str(path)
        if not path.is_file():
            raise AvatarkitError(f"{path}: missing (and no {refined.name} for the {split} split)")
        seq = _read_poses(path, None)
        n = len(seq["transl"])
        if max(indices) >= n:
            raise AvatarkitError(f"{path}: holds {n} frames, the {split} split needs frame {max(indices)} ({spec})")
        return [{k: v[i] if v.ndim == 2 else v for k, v in seq.items()} for i in indices], str(path)

    @property
    def body_model_path(self) -> Path | None:
        return find_body_model(self.root, "smpl")

    def body_params(self, timestep: int) -> dict[str, np.ndarray]:
        if timestep not in self._params:
            raise AvatarkitError(f"{self.root}: no frame lists timestep {timestep}")
        p = self._params[timestep]
        return smpl_record(p["betas"], p["global_orient"], p["body_pose"], p["transl"])

    def _params_source(self, timestep: int) -> str:
        return self._sources.get(timestep, f"timestep {timestep}")


def _unpaired(images: list[Path], masks: list[Path], root: Path) -> str:
    """Names the first image without a mask (or mask without an image), matched by the frame number in the name."""
    digits = lambda p: "".join(ch for ch in p.stem if ch.isdigit())  # noqa: E731
    image_keys, mask_keys = {digits(p): p for p in images}, {digits(p): p for p in masks}
    lonely_images = sorted(set(image_keys) - set(mask_keys))
    lonely_masks = sorted(set(mask_keys) - set(image_keys))
    counts = f"{len(masks)} .npy masks in {root / 'masks'} for {len(images)} images in {root / 'images'}; expected one per image"
    if lonely_masks:
        key = lonely_masks[0]
        return f"{root / 'images' / f'image_{key}.png'}: missing (its mask {mask_keys[key].name} exists); {counts}"
    if lonely_images:
        key = lonely_images[0]
        return f"{root / 'masks' / f'mask_{key}.npy'}: missing (its image {image_keys[key].name} exists); {counts}"
    return f"{root / 'masks'}: {counts}"


def _same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return all(np.array_equal(a[k], b[k]) for k in a)


def _read_camera(path: Path) -> tuple[np.ndarray, np.ndarray, int, int]:
    """K (avatarkit pixel convention), w2c, width and height of ``cameras.npz``."""
    data = load_npz(path)
    for key in ("intrinsic", "extrinsic", "height", "width"):
        if key not in data:
            raise AvatarkitError(f"{path}: key '{key}' missing; keys present: {sorted(data)}")
    K = numeric(data["intrinsic"], "intrinsic", path)
    w2c = numeric(data["extrinsic"], "extrinsic", path)
    if K.shape != (3, 3):
        raise AvatarkitError(f"{path}: 'intrinsic' has shape {list(K.shape)}, expected [3, 3]")
    if w2c.shape not in ((4, 4), (3, 4)):
        raise AvatarkitError(f"{path}: 'extrinsic' has shape {list(w2c.shape)}, expected [4, 4] world-to-camera")
    w2c = np.vstack([w2c[:3], [0, 0, 0, 1]])
    check_rotation(w2c[:3, :3], str(path), "extrinsic")
    sizes = []
    for key in ("width", "height"):
        value = numeric(data[key], key, path).reshape(-1)
        if value.size != 1 or value[0] < 1 or not float(value[0]).is_integer():
            raise AvatarkitError(f"{path}: '{key}' must be one positive integer, got {data[key].tolist()}")
        sizes.append(int(value[0]))
    return readonly(opencv_to_avatarkit_K(K)), readonly(w2c), sizes[0], sizes[1]


def _read_poses(path: Path, n_frames: int | None) -> dict[str, np.ndarray]:
    """``betas [S]`` and per-frame ``global_orient, body_pose, transl`` from a poses npz.

    Accepts InstantAvatar's ``thetas [T, 72]`` (root first) in place of
    ``global_orient`` and ``body_pose``.

    Args:
        path: ``poses.npz`` or ``poses/anim_nerf_{split}.npz``.
        n_frames: frames the file must hold (None: as many as ``transl`` has).
    """
    data = load_npz(path)
    if "thetas" in data and "body_pose" not in data:
        if "transl" not in data:
            raise AvatarkitError(f"{path}: key 'transl' missing; keys present: {sorted(data)}")
        n = n_frames if n_frames is not None else np.asarray(data["transl"]).reshape(-1, 3).shape[0]
        thetas = per_frame(data["thetas"], "thetas", 72, n, path)
        pose = {"global_orient": thetas[:, :3], "body_pose": thetas[:, 3:]}
    else:
        missing = [k for k in ("betas", "global_orient", "body_pose", "transl") if k not in data]
        if missing:
            raise AvatarkitError(f"{path}: key(s) {missing} missing (and no 'thetas'); keys present: {sorted(data)}")
        n = n_frames if n_frames is not None else np.asarray(data["transl"]).reshape(-1, 3).shape[0]
        pose = {k: per_frame(data[k], k, 3 if k == "global_orient" else 69, n, path) for k in ("global_orient", "body_pose")}
    if "betas" not in data:
        raise AvatarkitError(f"{path}: key 'betas' missing; keys present: {sorted(data)}")
    return {"betas": shape_vector(data["betas"], "betas", path), **pose, "transl": per_frame(data["transl"], "transl", 3, n, path)}
