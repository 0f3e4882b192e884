"""Split presets: which cameras and which frames each split holds.

A split is ``{"cameras": ..., "frames": [start, stop, step]}``. ``frames`` is a Python
slice over the dataset's frame list (``stop`` exclusive, ``null`` for the end), so the
InstantAvatar-style inclusive ``[start, end, step]`` becomes ``[start, end + 1, step]``.
``cameras`` is a list of camera indices (or names, for formats with named cameras),
``"all"``, or ``"others"`` (every camera the train split does not use). In the train
split ``"all"`` leaves out the cameras that val names, so a held-out camera is never
trained on; likewise train and val leave out the frames that test holds out (val is
novel views of training poses, test novel poses).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

from avatarkit.data.base import SPLITS
from avatarkit.errors import AvatarkitError


def frame_slice(spec: Any, n_frames: int, where: str) -> list[int]:
    """Frame indices that ``[start, stop, step]`` selects from ``n_frames`` frames.

    Args:
        spec: ``[start, stop, step]``, ``stop`` may be None; an empty list selects nothing.
        n_frames: frames the dataset has.
        where: the setting's name, for messages.
    """
    if spec is None or (isinstance(spec, Sequence) and len(spec) == 0):
        return []
    if isinstance(spec, (str, bytes)) or not isinstance(spec, Sequence) or len(spec) != 3:
        raise AvatarkitError(f"{where}: expected [start, stop, step] (stop may be null), got {spec!r}")
    start, stop, step = spec
    for name, value, optional in (("start", start, False), ("stop", stop, True), ("step", step, False)):
        if value is None and optional:
            continue
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise AvatarkitError(f"{where}: {name} must be a non-negative integer, got {value!r}")
    if step == 0:
        raise AvatarkitError(f"{where}: step must be at least 1, got 0")
    return list(range(n_frames))[slice(start, stop, step)]


def merge_splits(preset: Mapping[str, Any], overrides: Mapping[str, Any] | None, where: str) -> dict[str, dict]:
    """The preset's splits with the user's per-split keys laid over them.

    Args:
        preset: ``{split: {"cameras": ..., "frames": ...}}``.
        overrides: the same shape, any subset of splits and keys (None: none).
        where: the setting's name, for messages.
    """
    out = {name: dict(preset.get(name, {"cameras": [], "frames": []})) for name in SPLITS}
    for name, entry in (overrides or {}).items():
        if entry is None:
            continue
        if name not in SPLITS:
            raise AvatarkitError(f"{where}: unknown split '{name}'; expected {list(SPLITS)}")
        if not isinstance(entry, Mapping):
            raise AvatarkitError(f"{where}.{name}: expected {{cameras: ..., frames: [start, stop, step]}}, got {entry!r}")
        unknown = sorted(set(entry) - {"cameras", "frames"})
        if unknown:
            raise AvatarkitError(f"{where}.{name}: unknown key(s) {unknown}; expected 'cameras' and 'frames'")
        out[name].update({k: v for k, v in entry.items() if v is not None})  # null: keep the preset's
    return out


def select_cameras(splits: Mapping[str, Mapping], cameras: Sequence[Any], where: str) -> dict[str, list[Any]]:
    """Camera identifiers of each split, resolving ``"all"`` and ``"others"``.

    Args:
        splits: merged splits (see :func:`merge_splits`).
        cameras: every camera the dataset has, in order (indices or names).
        where: the setting's name, for messages.

    Returns:
        ``{split: [camera, ...]}`` in dataset order.
    """
    known = list(cameras)

    def listed(name: str) -> list[Any] | None:
        value = splits[name].get("cameras", [])
        if isinstance(value, str):
            return None
        if not isinstance(value, Sequence):
            raise AvatarkitError(f"{where}.{name}.cameras: expected a list, 'all' or 'others', got {value!r}")
        for cam in value:
            if cam not in known and str(cam) not in [str(k) for k in known]:
                raise AvatarkitError(f"{where}.{name}.cameras: no camera {cam!r}; the dataset has {known}")
        return [k for k in known if k in value or str(k) in [str(v) for v in value]]

    out: dict[str, list[Any]] = {}
    val_listed = listed("val") or []
    train_spec = splits["train"].get("cameras", [])
    if isinstance(train_spec, str):
        if train_spec != "all":
            raise AvatarkitError(f"{where}.train.cameras: expected a list or 'all', got {train_spec!r}")
        out["train"] = [k for k in known if k not in val_listed]
    else:
        out["train"] = listed("train") or []
    for name in ("val", "test"):
        spec = splits[name].get("cameras", [])
        if isinstance(spec, str):
            if spec == "all":
                out[name] = list(known)
            elif spec == "others":
                out[name] = [k for k in known if k not in out["train"]]
            else:
                raise AvatarkitError(f"{where}.{name}.cameras: expected a list, 'all' or 'others', got {spec!r}")
        else:
            out[name] = listed(name) or []
    return out


def select_frames(splits: Mapping[str, Mapping], n_frames: int, where: str) -> dict[str, list[int]]:
    """Frame indices of each split; train and val never keep a frame that test holds out.

    Args:
        splits: merged splits (see :func:`merge_splits`).
        n_frames: frames the dataset has.
        where: the setting's name, for messages.
    """
    out = {name: frame_slice(splits[name].get("frames"), n_frames, f"{where}.{name}.frames") for name in SPLITS}
    held_out = set(out["test"])
    out["train"] = [t for t in out["train"] if t not in held_out]
    out["val"] = [t for t in out["val"] if t not in held_out]  # val: novel views of training poses
    return out
