"""A trained avatar opened from a run folder or an avatar file.

``open_source`` gives the same :class:`AvatarSource` for both, so ``export``, ``render``
and ``view`` work on either; ``save_avatar`` writes one as an avatar file. The poses it
can take are in :mod:`avatarkit.avatar.poses`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import Tensor

from avatarkit.data.base import SPLITS, DatasetFormat, Frame
from avatarkit.data.perturbation import build_dataset
from avatarkit.deformers import DEFORMERS
from avatarkit.avatar import avatar_file
from avatarkit.avatar.avatar import Avatar, body_args, raster_settings, subject_shape
from avatarkit.avatar.run import find_run, load_run
from avatarkit.body_models import BODY_MODELS, BodyModel, BodyModelOutput
from avatarkit.devices import to_device
from avatarkit.errors import AvatarkitError
from avatarkit.gaussians import Gaussians, GaussianSet
from avatarkit.rasterizers import RASTERIZERS
from avatarkit.safe_io import yaml_text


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
        avatar: body model, deformer and Gaussians, and how they render.
        step: the training step of the weights.
        background: RGB in 0..1 the avatar was trained on.
        cameras: every split's cameras (frames; for an avatar file without images).
        params: unbatched body parameters per timestep, every split.
        origin: the run folder or avatar file it came from.
    """

    cfg: dict[str, Any]
    avatar: Avatar
    step: int
    background: tuple[float, float, float]
    cameras: dict[str, list[Frame]]
    params: dict[int, dict[str, np.ndarray]]
    origin: Path
    _data: DatasetFormat | None = field(default=None, repr=False)

    @property
    def sh_degree(self) -> int:
        return self.avatar.sh_degree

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
                self._data = build_dataset(self.cfg["data"])
                self._data.validate()
            except Exception as exc:
                raise AvatarkitError(
                    f"{self.origin}: the dataset the avatar was trained on is not available ({exc})"
                ) from exc
        return self._data

    def shape(self) -> dict[str, np.ndarray]:
        """The subject's shape arguments (:func:`subject_shape` of its first train timestep)."""
        train = self.timesteps("train") or sorted(self.params)
        return subject_shape(self.params[train[0]], self.avatar.body)

    def posed(self, pose: Pose) -> tuple[BodyModelOutput, Gaussians]:
        """The body model's output and the world-space Gaussians for ``pose``."""
        with torch.no_grad():
            body_out = self.avatar.body(**to_device(pose.args, self.avatar.device))
            return body_out, self.avatar.deform(body_out)


def open_source(
    run: str, outputs: str = "outputs", rasterizer: str | None = None, body_model_path: str | None = None,
    device: torch.device | None = None,
) -> AvatarSource:
    """Opens a run folder (or ``last``) or an avatar file.

    Args:
        run: a run folder, ``last`` (the newest run under ``outputs``) or an avatar file.
        outputs: where ``last`` looks.
        rasterizer: a registered backend name instead of the run's.
        body_model_path: the body-model file for an avatar file, instead of the one it names.
        device: where the avatar is rebuilt (the CPU when None), wherever it was trained.
    """
    if Path(run).is_file():
        source = from_avatar_file(Path(run), body_model_path)
    else:
        run_dir = find_run(run, outputs)
        loaded = load_run(run_dir)
        data = loaded.data
        params = {t: loaded.body_params(t) for t in sorted({f.timestep for s in SPLITS for f in data.frames(s)})}
        source = AvatarSource(loaded.cfg, loaded.avatar, loaded.step, tuple(data.background),
                              {s: loaded.frames(s) for s in SPLITS}, params, run_dir, data)  # fmt: skip
    if rasterizer:
        source.avatar.rasterizer = RASTERIZERS.build({"name": rasterizer})
    if device is not None:
        source.avatar.to(device)
    source.avatar.eval()
    return source


def resolved_model_path(cfg: dict[str, Any], data: DatasetFormat | None) -> str:
    """The model path a run's body model was built from (the dataset's when the config names none)."""
    path = cfg["body_model"].get("model_path") or ""
    if not path and data is not None and data.body_model_path is not None:
        path = str(data.body_model_path)
    return path


def model_file_of(body: BodyModel) -> Path | None:
    """The file a body model read (a cage's source's), where it has one."""
    for module in (body, getattr(body, "source", None)):
        path = getattr(module, "path", None)
        if path is not None and Path(path).is_file():
            return Path(path)
    return None


def save_avatar(path: Path, source: AvatarSource) -> Path:
    """Writes ``source`` as an avatar file (see :mod:`avatarkit.avatar.avatar_file`)."""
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
        "gaussians": {"params": {k: v.detach().cpu().clone() for k, v in g.params.items()},
                      "attrs": {k: v.cpu().clone() for k, v in g.attrs.items()}},
        "deformer": {k: v.detach().cpu().clone() for k, v in source.avatar.deformer.state_dict().items()},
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
    cfg = yaml_text.load(state["config"], f"{path}: 'config'")
    body_cfg = dict(cfg["body_model"])
    if body_model_path:
        body_cfg["model_path"] = str(body_model_path)
    model_path = body_cfg.get("model_path") or ""
    if model_path and not Path(model_path).exists():
        raise AvatarkitError(f"{path}: the body model file {model_path} is missing; give it with body_model_path=FILE")
    body = BODY_MODELS.build(body_cfg)
    want, model = state["body_model"].get("sha256", ""), model_file_of(body)
    if model is not None and not (isinstance(want, str) and len(want) == 64):
        raise AvatarkitError(f"{path}: 'body_model.sha256' is {want!r}, but the body model reads {model}; the file "
                             "cannot show which model it was trained with (damaged or edited)")  # fmt: skip
    if want and model is not None and avatar_file.sha256(model) != want:
        raise AvatarkitError(f"{path}: body model {model} is not the file the avatar was trained with "
                             f"(sha256 differs from {want[:12]}…); give that file with body_model_path=FILE")  # fmt: skip
    deformer = DEFORMERS.build(cfg["deformer"], body=body)
    timesteps = [int(t) for t in state["timesteps"]]
    params = {t: {k: v[i].numpy() for k, v in state["body_params"].items()} for i, t in enumerate(timesteps)}
    cameras = {s: unpack_cameras(state["cameras"].get(s), s) for s in SPLITS}
    first = cameras["train"][0].timestep if cameras["train"] else (timesteps[0] if timesteps else None)
    try:
        if first in params:  # the deformer's own modules (weight grids, networks) are built for the subject's shape
            deformer.prepare(body_args(subject_shape(params[first], body), torch.float32))
        deformer.load_state_dict(state["deformer"])
        gaussians = GaussianSet(state["gaussians"]["params"], state["gaussians"]["attrs"])
    except Exception as exc:  # shape or key mismatches in the stored state
        detail = " ".join(str(exc).split())  # torch's report spans lines
        raise AvatarkitError(f"{path}: stored deformer or Gaussians do not fit '{cfg['deformer']['name']}': {detail}") from exc
    avatar = Avatar(body, deformer, gaussians, state["sh_degree"], RASTERIZERS.build(cfg["rasterizer"]),
                    raster_settings(cfg.get("render", {})))  # fmt: skip
    return AvatarSource(cfg, avatar, state["step"], tuple(state["background"]), cameras, params, path)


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


