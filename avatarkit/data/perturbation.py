"""A dataset seen through a tracker's and a calibration's errors: ``data.fit_noise`` and
``data.camera_noise``.

Real captures come with body fits from a tracker and cameras from a calibration, both a
little off; the synthetic subjects are rendered from the very parameters their loaders
read. These settings perturb what a dataset reports, seeded, and leave its images (the
ground truth) untouched, so a run measures what imperfect fits and cameras cost and what
refinement wins back (docs/data.md "Imperfect fits and cameras").

- ``fit_noise`` perturbs every timestep's body parameters, as a tracker errs on every
  frame it fits: each joint's rotation (``*_pose`` arguments, three numbers a joint) is
  composed with a rotation whose axis-angle components are drawn from N(0, ``joint_deg``²),
  the root (``global_orient``) likewise with ``root_deg``, the translation gets
  N(0, ``transl_m``²) per axis and FLAME's expression N(0, ``expression``²) per coefficient.
  The shape (``betas``) gets N(0, ``betas``²) per coefficient, drawn once for the subject:
  a tracker fits one shape to a person, so its error is the same in every frame.
- ``camera_noise`` perturbs each camera that the train split uses, by exactly the given
  amounts in seeded directions: the principal point moves ``principal_px`` pixels, the focal
  length scales by 1 ± ``focal_rel``, the rotation turns ``rotation_deg`` about a random axis
  and the centre moves ``translation_m``. The error belongs to the physical camera, so every
  frame of it (its novel-pose frames too) carries it. The held-out cameras of the val split
  stay exact: a novel-view score then measures the avatar, not the error of the camera it
  is scored through.

Draws are seeded per timestep and per camera, so a frame's error does not depend on which
other frames a split lists.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from avatarkit.checks import check_range
from avatarkit.data.base import DATASETS, DatasetFormat, Frame
from avatarkit.errors import AvatarkitError


@dataclass(frozen=True)
class FitNoise:
    """Tracker-like errors on the body fits (standard deviations)."""

    joint_deg: float = 0.0  # per joint and axis
    root_deg: float = 0.0  # per axis of global_orient
    transl_m: float = 0.0  # per axis of transl, metres
    expression: float = 0.0  # per expression coefficient
    betas: float = 0.0  # per shape coefficient, one draw for the subject
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("joint_deg", "root_deg", "transl_m", "expression", "betas"):
            check_range(f"data.fit_noise.{name}", getattr(self, name), 0, 90 if name.endswith("deg") else 10)
        check_range("data.fit_noise.seed", self.seed, 0, integer=True)

    @property
    def active(self) -> bool:
        return any((self.joint_deg, self.root_deg, self.transl_m, self.expression, self.betas))


@dataclass(frozen=True)
class CameraNoise:
    """Calibration errors of the training cameras (exact magnitudes, seeded directions)."""

    principal_px: float = 0.0  # principal-point shift, pixels of the full-size image
    focal_rel: float = 0.0  # focal lengths scaled by 1 ± this
    rotation_deg: float = 0.0  # rotation error about a random axis
    translation_m: float = 0.0  # camera-centre error, metres
    seed: int = 0

    def __post_init__(self) -> None:
        check_range("data.camera_noise.principal_px", self.principal_px, 0, 1000)
        check_range("data.camera_noise.focal_rel", self.focal_rel, 0, 0.5)
        check_range("data.camera_noise.rotation_deg", self.rotation_deg, 0, 30)
        check_range("data.camera_noise.translation_m", self.translation_m, 0, 10)
        check_range("data.camera_noise.seed", self.seed, 0, integer=True)

    @property
    def active(self) -> bool:
        return any((self.principal_px, self.focal_rel, self.rotation_deg, self.translation_m))


#: The keys every dataset node carries (conf/store.py), with their settings classes.
NOISE_KEYS = {"fit_noise": FitNoise, "camera_noise": CameraNoise}


def noise_settings(cfg: dict[str, Any]) -> tuple[FitNoise, CameraNoise]:
    """The ``fit_noise`` and ``camera_noise`` of a ``data`` config (absent: none)."""
    out = []
    for key, cls in NOISE_KEYS.items():
        value = cfg.get(key) or {}
        if not isinstance(value, dict):
            raise AvatarkitError(f"data.{key} must be a mapping of {[f.name for f in dataclasses.fields(cls)]}, got {value!r}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(value) - known)
        if unknown:
            raise AvatarkitError(f"data.{key}: unknown key(s) {unknown}; expected some of {sorted(known)}")
        out.append(cls(**value))
    return out[0], out[1]


def build_dataset(cfg: dict[str, Any]) -> DatasetFormat:
    """The dataset of a ``data`` config, with its fit and camera noise applied where set."""
    cfg = dict(cfg)
    fit, camera = noise_settings({k: cfg.pop(k, None) for k in NOISE_KEYS})
    data = DATASETS.build(cfg)
    return PerturbedDataset(data, fit, camera) if fit.active or camera.active else data


def _draw_rotation(rng: np.random.Generator, std_rad: float, n: int) -> np.ndarray:
    """``n`` rotation matrices whose axis-angle components are N(0, std²). [n, 3, 3]"""
    return Rotation.from_rotvec(rng.normal(0.0, std_rad, (n, 3))).as_matrix()


def _unit(rng: np.random.Generator, size: int) -> np.ndarray:
    v = rng.normal(size=size)
    return v / np.linalg.norm(v)


def perturb_params(params: dict[str, np.ndarray], noise: FitNoise, timestep: int) -> dict[str, np.ndarray]:
    """One timestep's body parameters with tracker-like errors (see the module docstring)."""
    rng = np.random.default_rng([noise.seed, timestep])
    out = {k: np.array(v, copy=True) for k, v in params.items()}
    for key in sorted(out):  # sorted: the draws do not depend on the file's key order
        value = out[key]
        std = {"global_orient": noise.root_deg}.get(key, noise.joint_deg if key.endswith("_pose") else None)
        if std is not None and value.size % 3 == 0 and std > 0:
            rotations = Rotation.from_rotvec(value.reshape(-1, 3).astype(np.float64)).as_matrix()  # [J, 3, 3]
            noisy = rotations @ _draw_rotation(rng, math.radians(std), len(rotations))  # a local error per joint
            out[key] = Rotation.from_matrix(noisy).as_rotvec().reshape(value.shape).astype(value.dtype)
        elif key == "transl" and noise.transl_m > 0:
            out[key] = (value + rng.normal(0.0, noise.transl_m, value.shape)).astype(value.dtype)
        elif key in ("expression", "expr") and noise.expression > 0:
            out[key] = (value + rng.normal(0.0, noise.expression, value.shape)).astype(value.dtype)
        elif key == "betas" and noise.betas > 0:  # a stream of its own, not the timestep's
            subject = np.random.default_rng(np.random.SeedSequence(noise.seed, spawn_key=(1,)))
            out[key] = (value + subject.normal(0.0, noise.betas, value.shape)).astype(value.dtype)
    return out


def perturb_camera(frame: Frame, noise: CameraNoise) -> Frame:
    """``frame`` with its camera's calibration error (drawn per camera index)."""
    rng = np.random.default_rng([noise.seed, frame.camera])
    K = frame.K.astype(np.float64).copy()
    K[:2, 2] += noise.principal_px * _unit(rng, 2)
    K[0, 0] *= 1 + noise.focal_rel * rng.choice([-1.0, 1.0])
    K[1, 1] *= K[0, 0] / frame.K[0, 0]  # one focal error: the pixels stay square
    error = np.eye(4)
    error[:3, :3] = Rotation.from_rotvec(math.radians(noise.rotation_deg) * _unit(rng, 3)).as_matrix()
    w2c = error @ frame.w2c.astype(np.float64)
    centre = -w2c[:3, :3].T @ w2c[:3, 3] + noise.translation_m * _unit(rng, 3)
    w2c[:3, 3] = -w2c[:3, :3] @ centre
    return dataclasses.replace(frame, K=K.astype(frame.K.dtype), w2c=w2c.astype(frame.w2c.dtype))


class PerturbedDataset(DatasetFormat):
    """``inner`` with its body fits and training cameras perturbed; its images unchanged.

    Everything else (loading, validation, the format's own attributes) is the inner
    dataset's.
    """

    def __init__(self, inner: DatasetFormat, fit: FitNoise, camera: CameraNoise):
        self.inner, self.fit, self.camera = inner, fit, camera
        self.cfg, self._cache, self._background = inner.cfg, inner._cache, inner._background
        noisy = {f.camera for f in inner.frames("train")} if camera.active else set()
        self._frames = {split: [perturb_camera(f, camera) if f.camera in noisy else f for f in frames]
                        for split, frames in inner._frames.items()}  # fmt: skip

    def __getattr__(self, name: str) -> Any:  # the format's own attributes (root, paths ...)
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    @property
    def body_kind(self) -> str:
        return self.inner.body_kind

    @property
    def body_model_path(self):
        return self.inner.body_model_path

    def body_params(self, timestep: int) -> dict[str, np.ndarray]:
        params = self.inner.body_params(timestep)
        return perturb_params(params, self.fit, timestep) if self.fit.active else params

    def validate(self, workers: int = 4) -> None:
        self.inner.validate(workers)

    def _decode(self, frame: Frame):
        return self.inner._decode(frame)

    def _params_source(self, timestep: int) -> str:
        return self.inner._params_source(timestep)
