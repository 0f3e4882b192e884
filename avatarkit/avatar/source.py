"""A trained avatar opened from a run folder or an avatar file, and the poses it can take.

``open_source`` gives the same :class:`AvatarSource` for both, so ``export``, ``render``
and ``view`` work on either. Poses come from a dataset split, from a pose file (an npz of
body-model arguments in smplx names, one row per frame) or the canonical (rest) pose.
"""

from __future__ import annotations

import inspect
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import Tensor

from avatarkit.body_models import BODY_MODELS
from avatarkit.data.base import DATASETS, SPLITS, DatasetFormat, Frame
from avatarkit.safe_io.npyfiles import load_npz
from avatarkit.deformers import DEFORMERS
from avatarkit.avatar.avatar import Avatar, body_args, find_run, load_run
from avatarkit.errors import AvatarkitError
from avatarkit.export import avatar_file
from avatarkit.gaussians import Gaussians, GaussianSet
from avatarkit.rasterizers import RASTERIZERS


@dataclass
class Pose:
    """One frame's body-model arguments, batch 1, with a name for files and messages."""

    label: str
    args: dict[str, Tensor]
    timestep: int | None = None  # the dataset timestep, where it came from one


@dataclass
class AvatarSource:
    """Everything ``export``, ``render`` and ``view`` need of a trained avatar.

    Attributes:
        cfg: the run config (plain dicts).
        avatar: body model, deformer and Gaussians.
        rasterizer: the backend that renders it.
        step: the training step of the weights.
        background: RGB in 0..1 the avatar was trained on.
        cameras: every split's cameras (frames; for an avatar file without images).
        params: unbatched body parameters per timestep, every split.
        origin: the run folder or avatar file it came from.
    """

    cfg: dict[str, Any]
    avatar: Avatar
    rasterizer: Any
    step: int
    background: tuple[float, float, float]
    cameras: dict[str, list[Frame]]
    params: dict[int, dict[str, np.ndarray]]
    origin: Path
    _data: DatasetFormat | None = field(default=None, repr=False)

    @property
    def sh_degree(self) -> int:
        return self.avatar.sh_degree

    @property
    def render_cfg(self) -> dict[str, Any]:
        return dict(self.cfg.get("render", {}))

    def out_dir(self, kind: str) -> Path:
        """Where outputs of ``kind`` go by default: ``<run>/<kind>/``, or beside the avatar file."""
        return self.origin / kind if self.origin.is_dir() else self.origin.parent

    def timesteps(self, split: str) -> list[int]:
        """Sorted timesteps of ``split``; ``all`` for every split together."""
        if split == "all":
            return sorted(self.params)
        if split not in self.cameras:
            raise AvatarkitError(f"split '{split}' is not one of {[*SPLITS, 'all']}")
        return sorted({f.timestep for f in self.cameras[split]})

    def frames(self, split: str) -> list[Frame]:
        return [f for s in SPLITS for f in self.cameras[s]] if split == "all" else list(self.cameras[split])

    def data(self) -> DatasetFormat:
        """The dataset (for ground-truth images); built from the stored config for avatar files."""
        if self._data is None:
            try:
                self._data = DATASETS.build(self.cfg["data"])
                self._data.validate()
            except Exception as exc:
                raise AvatarkitError(
                    f"{self.origin}: the dataset the avatar was trained on is not available ({exc})"
                ) from exc
        return self._data

    def betas(self) -> dict[str, np.ndarray]:
        """The subject's shape arguments (``betas``, Anny's ``phenotype``), from its first train timestep."""
        train = self.timesteps("train") or sorted(self.params)
        first = self.params[train[0]]
        return {k: v for k, v in first.items() if k in ("betas", "phenotype", "local_changes")}

    def posed(self, pose: Pose) -> tuple[Any, Gaussians]:
        """The body model's output and the world-space Gaussians for ``pose``."""
        with torch.no_grad():
            body_out = self.avatar.body(**pose.args)
            return body_out, self.avatar.deform(body_out)


def open_source(
    run: str, outputs: str = "outputs", rasterizer: str | None = None, body_model_path: str | None = None
) -> AvatarSource:
    """Opens a run folder (or ``last``) or an avatar file.

    Args:
        run: a run folder, ``last`` (the newest run under ``outputs``) or an avatar file.
        outputs: where ``last`` looks.
        rasterizer: a registered backend name instead of the run's.
        body_model_path: the body-model file for an avatar file, instead of the one it names.
    """
    if Path(run).is_file():
        source = from_avatar_file(Path(run), body_model_path)
    else:
        run_dir = find_run(run, outputs)
        loaded = load_run(run_dir)
        data = loaded.data
        params = {t: data.body_params(t) for t in sorted({f.timestep for s in SPLITS for f in data.frames(s)})}
        source = AvatarSource(loaded.cfg, loaded.avatar, loaded.rasterizer, loaded.step, tuple(data.background),
                              {s: data.frames(s) for s in SPLITS}, params, run_dir, data)  # fmt: skip
    if rasterizer:
        source.rasterizer = RASTERIZERS.build({"name": rasterizer})
    source.avatar.eval()
    return source


def plain_name(value: Any, fallback: str) -> str:
    """A value read from a file made safe as part of a file name: letters, digits, ``._+-``.

    Separators, ``..`` and anything else are replaced, so a crafted ``method_name`` such as
    ``../../x`` cannot place an output outside its folder.
    """
    text = re.sub(r"[^A-Za-z0-9._+-]", "_", str(value or "")).lstrip(".")
    return text or fallback


def body_arg_names(body: torch.nn.Module) -> list[str]:
    """The keyword arguments a body model's forward takes (a cage takes its source's)."""
    params = inspect.signature(body.forward).parameters
    if any(p.kind is p.VAR_KEYWORD for p in params.values()) and hasattr(body, "source"):
        return body_arg_names(body.source)
    return [n for n, p in params.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]


def resolved_model_path(cfg: dict[str, Any], data: DatasetFormat | None) -> str:
    """The model path a run's body model was built from (the dataset's when the config names none)."""
    path = cfg["body_model"].get("model_path") or ""
    if not path and data is not None and data.body_model_path is not None:
        path = str(data.body_model_path)
    return path


def model_file_of(body: torch.nn.Module) -> Path | None:
    """The file a body model read (a cage's source's), where it has one."""
    for module in (body, getattr(body, "source", None)):
        path = getattr(module, "path", None)
        if path is not None and Path(path).is_file():
            return Path(path)
    return None


def save_avatar(path: Path, source: AvatarSource) -> Path:
    """Writes ``source`` as an avatar file (see :mod:`avatarkit.export.avatar_file`)."""
    cfg = dict(source.cfg)
    cfg["body_model"] = dict(cfg["body_model"], model_path=resolved_model_path(cfg, source._data))
    model = model_file_of(source.avatar.body)
    timesteps, stacked = avatar_file.pack_params(source.params)
    g = source.avatar.gaussians
    avatar_file.write(path, {
        "format": avatar_file.FORMAT,
        "config": yaml.safe_dump(cfg, sort_keys=False),
        "step": int(source.step),
        "sh_degree": int(source.sh_degree),
        "gaussians": {"params": {k: v.detach().clone() for k, v in g.params.items()},
                      "attrs": {k: v.clone() for k, v in g.attrs.items()}},
        "deformer": {k: v.detach().clone() for k, v in source.avatar.deformer.state_dict().items()},
        "body_model": {"name": cfg["body_model"]["name"], "path": str(model or cfg["body_model"]["model_path"]),
                       "sha256": avatar_file.sha256(model) if model else ""},
        "background": [float(c) for c in source.background],
        "timesteps": timesteps,
        "body_params": stacked,
        "cameras": {s: avatar_file.pack_cameras(source.cameras[s]) for s in SPLITS},
    })  # fmt: skip
    return path


def from_avatar_file(path: Path, body_model_path: str | None = None) -> AvatarSource:
    """Rebuilds an avatar from an avatar file: body model, deformer state and Gaussians."""
    state = avatar_file.read(path)
    cfg = yaml.safe_load(state["config"])
    body_cfg = dict(cfg["body_model"])
    if body_model_path:
        body_cfg["model_path"] = str(body_model_path)
    model_path = body_cfg.get("model_path") or ""
    if model_path and not Path(model_path).exists():
        raise AvatarkitError(f"{path}: the body model file {model_path} is missing; give it with body_model_path=FILE")
    body = BODY_MODELS.build(body_cfg)
    want, model = state["body_model"].get("sha256", ""), model_file_of(body)
    if want and model is not None and avatar_file.sha256(model) != want:
        raise AvatarkitError(f"{path}: body model {model} is not the file the avatar was trained with "
                             f"(sha256 differs from {want[:12]}…); give that file with body_model_path=FILE")  # fmt: skip
    deformer = DEFORMERS.build(cfg["deformer"], body=body)
    try:
        deformer.load_state_dict(state["deformer"])
        gaussians = GaussianSet(state["gaussians"]["params"], state["gaussians"]["attrs"])
    except Exception as exc:  # shape or key mismatches in the stored state
        detail = " ".join(str(exc).split())  # torch's report spans lines
        raise AvatarkitError(f"{path}: stored deformer or Gaussians do not fit '{cfg['deformer']['name']}': {detail}") from exc
    avatar = Avatar(body, deformer, gaussians, state["sh_degree"])
    timesteps = [int(t) for t in state["timesteps"]]
    params = {t: {k: v[i].numpy() for k, v in state["body_params"].items()} for i, t in enumerate(timesteps)}
    cameras = {s: unpack_cameras(state["cameras"].get(s), s) for s in SPLITS}
    return AvatarSource(cfg, avatar, RASTERIZERS.build(cfg["rasterizer"]), state["step"],
                        tuple(state["background"]), cameras, params, path)  # fmt: skip


def unpack_cameras(cams: dict[str, Tensor] | None, split: str) -> list[Frame]:
    if cams is None:
        return []
    frames = []
    for i in range(cams["K"].shape[0]):
        t, c = int(cams["timestep"][i]), int(cams["camera"][i])
        w, h = (int(x) for x in cams["size"][i])
        frames.append(Frame(Path(f"<{split} camera {c} timestep {t}>"), None, cams["K"][i].numpy(),
                            cams["w2c"][i].numpy(), w, h, t, c, split))  # fmt: skip
    return frames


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
    return Pose("canonical", body_args(source.betas(), torch.float32))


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
    accepted = body_arg_names(source.avatar.body)
    unknown = sorted(set(arrays) - set(accepted))
    if unknown:
        raise AvatarkitError(f"{path}: unknown key(s) {unknown}; this body model takes {accepted}")
    notes = [f"{path.name}: '{k}' ignored, the avatar keeps its own shape" for k in sorted(arrays) if k in source.betas()]
    rows: dict[str, np.ndarray] = {}
    for k, v in arrays.items():
        if k in source.betas():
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
    shape = {k: v for k, v in source.betas().items()}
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


def start_training_from(trainer: Any, path: Path) -> None:
    """Loads an avatar file's Gaussians and deformer state into a new run (``train init_from=FILE``).

    The run's method must match the avatar's: same body model and deformer, per-Gaussian
    tensors of the same trailing shapes (so the same SH degree), the same deformer state.
    """
    state = avatar_file.read(path)
    saved = yaml.safe_load(state["config"])
    for key in ("body_model", "deformer"):
        if saved[key]["name"] != trainer.cfg[key]["name"]:
            raise AvatarkitError(f"{path}: the avatar uses {key} '{saved[key]['name']}', this run "
                                 f"'{trainer.cfg[key]['name']}'; pass {key}={saved[key]['name']}")  # fmt: skip
    current = trainer.avatar.gaussians.tensors()
    stored = {**state["gaussians"]["params"], **state["gaussians"]["attrs"]}
    if set(stored) != set(current):
        raise AvatarkitError(f"{path}: the avatar's Gaussians hold {sorted(stored)}, this run's deformer {sorted(current)}")
    for name, value in stored.items():
        if value.shape[1:] != current[name].shape[1:]:
            raise AvatarkitError(f"{path}: Gaussian '{name}' is [N, {', '.join(map(str, value.shape[1:]))}] there, "
                                 f"[N, {', '.join(map(str, current[name].shape[1:]))}] in this run "
                                 "(another train.sh_degree or deformer setting?)")  # fmt: skip
    own = trainer.avatar.deformer.state_dict()
    diff = sorted(k for k in set(own) | set(state["deformer"])
                  if k not in own or k not in state["deformer"] or own[k].shape != state["deformer"][k].shape)  # fmt: skip
    if diff:
        raise AvatarkitError(f"{path}: deformer state does not fit this run's deformer (differs at {diff[:5]})")
    trainer.start_from(state["gaussians"], state["deformer"])
