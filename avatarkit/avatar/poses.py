"""The poses a trained avatar can take: a dataset timestep, the canonical (rest) pose, or
the frames of a pose file (an npz of body-model arguments in smplx names, one row per frame)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from avatarkit.avatar.avatar import body_args
from avatarkit.avatar.source import AvatarSource, Pose
from avatarkit.errors import AvatarkitError
from avatarkit.safe_io.npyfiles import load_npz


def dataset_pose(source: AvatarSource, split: str, timestep: int | None) -> Pose:
    """The pose of one timestep of a split (its first when ``timestep`` is None)."""
    timesteps = source.timesteps(split)
    if not timesteps:
        raise AvatarkitError(f"split '{split}' has no frames")
    t = timesteps[0] if timestep is None else int(timestep)
    if t not in timesteps:
        raise AvatarkitError(f"timestep {t} is not in split '{split}' (has {timesteps[0]}..{timesteps[-1]})")
    return Pose(f"{split}_{t:05d}", body_args(source.params[t], torch.float32), t)


def canonical_pose(source: AvatarSource) -> Pose:
    """The rest pose with the subject's shape, as the trainer places the Gaussians."""
    return Pose("canonical", body_args(source.shape(), torch.float32))


def read_pose_file(path: Path, source: AvatarSource) -> tuple[list[Pose], list[str]]:
    """Every frame of a pose file, with notes on what was ignored.

    The file is an npz of body-model arguments in smplx names (``global_orient``,
    ``body_pose``, ``jaw_pose``, ``expression``, ``transl`` ...), each [T, D] or [D] (one
    frame, or shared by all). ``betas`` are ignored: the avatar keeps its subject's shape.
    """
    path = Path(path)
    if not path.is_file():
        raise AvatarkitError(f"{path}: pose file not found")
    arrays = load_npz(path)
    accepted = source.avatar.body.parameter_names()
    unknown = sorted(set(arrays) - set(accepted))
    if unknown:
        raise AvatarkitError(f"{path}: unknown key(s) {unknown}; this body model takes {accepted}")
    shape = source.shape()
    notes = [f"{path.name}: '{k}' ignored, the avatar keeps its own shape" for k in sorted(arrays) if k in shape]
    rows: dict[str, np.ndarray] = {}
    for k, v in arrays.items():
        if k in shape:
            continue
        if v.dtype.kind not in "fiu" or not np.isfinite(v).all():
            raise AvatarkitError(f"{path}: '{k}' must be finite numbers, found dtype {v.dtype}")
        rows[k] = v.reshape(1, -1) if v.ndim == 1 else v.reshape(v.shape[0], -1)  # [T, D]
    lengths = {k: v.shape[0] for k, v in rows.items() if v.shape[0] != 1}
    if len(set(lengths.values())) > 1:
        raise AvatarkitError(f"{path}: arrays disagree on the number of frames: {lengths}")
    T = next(iter(lengths.values()), 1)
    if not rows:
        raise AvatarkitError(f"{path}: holds no pose arguments (expected some of {accepted})")
    poses = []
    for i in range(T):
        frame = {**shape, **{k: v[i if v.shape[0] > 1 else 0] for k, v in rows.items()}}
        poses.append(Pose(f"{path.stem}_{i:05d}", body_args(frame, torch.float32)))
    check_pose(poses[0], source, str(path))
    return poses, notes


def check_pose(pose: Pose, source: AvatarSource, where: str) -> None:
    """Poses the body once so a badly sized argument is reported naming its file."""
    try:
        with torch.no_grad():
            source.avatar.body(**pose.args)
    except AvatarkitError as exc:
        raise AvatarkitError(f"{where}: {exc}") from exc


def select_pose(source: AvatarSource, split: str, timestep: int | None, pose_file: str | None,
                pose_index: int, canonical: bool) -> tuple[Pose, list[str]]:  # fmt: skip
    """One pose: the canonical one, a frame of a pose file, or a dataset timestep."""
    if canonical:
        return canonical_pose(source), []
    if pose_file:
        poses, notes = read_pose_file(Path(pose_file), source)
        if not 0 <= pose_index < len(poses):
            raise AvatarkitError(f"{pose_file}: pose_index {pose_index} is outside 0..{len(poses) - 1}")
        return poses[pose_index], notes
    return dataset_pose(source, split, timestep), []


def sequence(source: AvatarSource, split: str, pose_file: str | None) -> tuple[list[Pose], list[str]]:
    """Every pose of a pose file, or of a split's timesteps in order."""
    if pose_file:
        return read_pose_file(Path(pose_file), source)
    timesteps = source.timesteps(split)
    if not timesteps:
        raise AvatarkitError(f"split '{split}' has no frames")
    return [dataset_pose(source, split, t) for t in timesteps], []
