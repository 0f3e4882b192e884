"""What training learns about the capture besides the avatar: per-timestep body parameters
(``train.refine_poses``, as GART, HUGS and GaussianAvatars refine their fits) and per-camera
calibration corrections (``train.refine_cameras``, avatarkit's own).

A refined run keeps both in its checkpoints; loaded, its training timesteps pose with the
refined parameters and every frame of a refined camera renders through the corrected
calibration (eval's novel views of training timesteps, export, render), while unseen
timesteps keep the dataset's parameters (or eval's test-time fit) and held-out cameras their
own calibration.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import Tensor, nn

from avatarkit.checks import check_range
from avatarkit.data.base import Frame
from avatarkit.errors import AvatarkitError
from avatarkit.gaussians import CovarianceGaussians, Gaussians
from avatarkit.rotations import axis_angle_to_rotmat, rot6d_to_rotmat, rotmat_to_6d


@dataclass(frozen=True)
class PoseRefineSettings:
    """``train.refine_poses``: which body parameters of each training timestep are learned.

    Attributes:
        enabled: learn them.
        lr: Adam's rate per body-parameter name (``global_orient``, ``body_pose``, ``transl``,
            FLAME's ``neck_pose``, ``jaw_pose``, ``expression`` ...).
        from_step: the steps after this many update them, in the method's paper steps (scaled
            with the run's length like the schedule); until then their gradients are dropped.
        eps: Adam's epsilon for these parameters.
        joint: the parameters of all timesteps are one tensor per name in one Adam, so a
            timestep not drawn keeps moving on its moments (GART, HUGS, GaussianAvatars);
            false: one tensor per timestep, updated only when drawn.
        rotation: how rotations are learned: ``axis_angle`` (GART, GaussianAvatars: the
            dataset's own numbers) or ``6d`` (HUGS: the first two rows of each matrix).
    """

    enabled: bool = False
    lr: dict[str, float] = field(default_factory=dict)
    from_step: int = 0
    eps: float = 1e-8
    joint: bool = True
    rotation: str = "axis_angle"

    def __post_init__(self) -> None:
        if self.rotation not in ROTATION_FORMS:
            raise AvatarkitError(f"train.refine_poses.rotation must be one of {list(ROTATION_FORMS)}, got {self.rotation!r}")
        if self.enabled and not self.lr:
            raise AvatarkitError("train.refine_poses.enabled needs train.refine_poses.lr: {<body parameter>: <rate>}")
        for name, rate in self.lr.items():
            check_range(f"train.refine_poses.lr.{name}", rate, 0)
        check_range("train.refine_poses.from_step", self.from_step, 0, integer=True)
        check_range("train.refine_poses.eps", self.eps, 0, 1, open_low=True)


@dataclass(frozen=True)
class CameraRefineSettings:
    """``train.refine_cameras``: a calibration correction per training camera.

    Attributes:
        enabled: learn it.
        lr: Adam's rate of each part: ``principal`` (pixels of the full-size image),
            ``focal`` (log of the focal-length factor), ``rotation`` (axis-angle, radians),
            ``translation`` (metres, in the camera's frame).
        from_step: the steps after this many update it, in the method's paper steps (scaled).
    """

    enabled: bool = False
    lr: dict[str, float] = field(default_factory=lambda: {"principal": 5e-3, "focal": 1e-5, "rotation": 1e-5,
                                                          "translation": 1e-5})  # fmt: skip
    from_step: int = 0

    def __post_init__(self) -> None:
        unknown = sorted(set(self.lr) - set(CAMERA_PARTS))
        if unknown:
            raise AvatarkitError(f"train.refine_cameras.lr: unknown part(s) {unknown}; expected some of {list(CAMERA_PARTS)}")
        for name, rate in self.lr.items():
            check_range(f"train.refine_cameras.lr.{name}", rate, 0)
        check_range("train.refine_cameras.from_step", self.from_step, 0, integer=True)


#: Per-frame body parameters by their smplx names, of every body a method may be swapped onto.
FRAME_PARAMETERS = ("global_orient", "body_pose", "transl", "neck_pose", "jaw_pose", "leye_pose", "reye_pose",
                    "expression", "left_hand_pose", "right_hand_pose")  # fmt: skip


def refined_names(lr: dict[str, float], available: list[str]) -> list[str]:
    """The parameters of ``train.refine_poses.lr`` that the subject's body takes, in order.

    A method's rates name its own body's parameters (GaussianAvatars FLAME's jaw, GART SMPL's
    body pose); swapped onto another body, those that body lacks are left out. A name that no
    body takes is a typo and refused.

    Args:
        lr: the rates by parameter name.
        available: the dataset's per-timestep parameter names.
    """
    unknown = sorted(set(lr) - set(FRAME_PARAMETERS) - set(available))
    if unknown:
        raise AvatarkitError(f"train.refine_poses.lr names {unknown}, which no body takes per frame; "
                             f"this dataset's parameters are {sorted(available)}")  # fmt: skip
    return [n for n in lr if n in available]


def settings_of(cls: type, key: str, value: Any):
    """A settings dataclass from its config mapping, unknown keys named."""
    value = dict(value or {})
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(value) - known)
    if unknown:
        raise AvatarkitError(f"{key}: unknown key(s) {unknown}; expected some of {sorted(known)}")
    return cls(**value)


#: How :class:`PoseRefinement` may hold rotations.
ROTATION_FORMS = ("axis_angle", "6d")


def is_rotation(name: str) -> bool:
    """Whether a body parameter holds axis-angle rotations (``global_orient``, ``*_pose``)."""
    return name == "global_orient" or name.endswith("_pose")


class PoseRefinement(nn.Module):
    """Learned body parameters of the training timesteps, initialised to the dataset's.

    Args:
        given: batch-1 body parameters per timestep. {timestep: {name: [1, k]}}
        names: the parameters that are learned.
        joint: one tensor per name for all timesteps (True) or one per timestep.
        rotation: ``axis_angle`` or ``6d``: the form rotations are learned in.
    """

    def __init__(self, given: dict[int, dict[str, Tensor]], names: list[str], joint: bool = True,
                 rotation: str = "axis_angle"):  # fmt: skip
        super().__init__()
        first = given[min(given)]
        missing = sorted(set(names) - set(first))
        if missing:
            raise AvatarkitError(f"train.refine_poses.lr names {missing}, which are not body parameters of this "
                                 f"dataset; its parameters are {sorted(first)}")  # fmt: skip
        self.timesteps = sorted(given)
        self.rows = {t: i for i, t in enumerate(self.timesteps)}
        self.joint = joint
        self.names = list(names)
        self.six_d = {n for n in names if rotation == "6d" and is_rotation(n)}
        start = {t: {n: self._stored(n, given[t][n]) for n in names} for t in self.timesteps}
        if joint:
            self.values = nn.ParameterDict({n: nn.Parameter(torch.cat([start[t][n] for t in self.timesteps]))
                                            for n in names})  # [T, k] per name  fmt: skip
        else:
            self.values = nn.ParameterDict({f"{n}@{t}": nn.Parameter(start[t][n])
                                            for n in names for t in self.timesteps})  # [1, k]  fmt: skip

    def _stored(self, name: str, value: Tensor) -> Tensor:
        """A parameter as it is learned: axis-angle [1, 3J] as 6-d [1, 6J] where rotations are 6-d."""
        if name not in self.six_d:
            return value.detach().clone()
        return rotmat_to_6d(axis_angle_to_rotmat(value.detach().reshape(-1, 3))).reshape(1, -1)

    def _given_form(self, name: str, value: Tensor) -> Tensor:
        """A learned parameter as the body model takes it: 6-d rows become matrices [1, J, 3, 3]."""
        return rot6d_to_rotmat(value.reshape(1, -1, 6)) if name in self.six_d else value

    def groups(self, lr: dict[str, float]) -> list[dict[str, Any]]:
        """Adam parameter groups, one per body-parameter name."""
        return [{"params": [p for key, p in self.values.items() if key.split("@")[0] == n], "lr": lr[n],
                 "name": f"poses.{n}"} for n in self.names]  # fmt: skip

    def params(self, timestep: int, given: dict[str, Tensor]) -> dict[str, Tensor]:
        """``given`` with the learned parameters of ``timestep`` in place. {name: [1, k]}"""
        return {**given, **{n: self._given_form(n, v) for n, v in self.stored(timestep).items()}}

    def stored(self, timestep: int) -> dict[str, Tensor]:
        """The learned tensors of ``timestep`` as they are stored (views of the parameters). {name: [1, k]}"""
        row = self.rows[timestep]
        if self.joint:
            return {n: self.values[n][row : row + 1] for n in self.names}
        return {n: self.values[f"{n}@{timestep}"] for n in self.names}

    def table(self) -> dict[int, dict[str, np.ndarray]]:
        """The learned parameters, unbatched, in the dataset's form (axis-angle rotations), per timestep."""
        out: dict[int, dict[str, np.ndarray]] = {}
        for t in self.timesteps:
            row = {}
            for n, v in self.stored(t).items():
                v = v.detach().cpu().double()
                if n in self.six_d:
                    v = torch.as_tensor(Rotation.from_matrix(rot6d_to_rotmat(v.reshape(-1, 6)).numpy()).as_rotvec(), device="cpu")  # cpu: host table
                row[n] = v.reshape(-1).numpy()
            out[t] = row
        return out


#: A camera correction's parts and their widths.
CAMERA_PARTS = {"principal": 2, "focal": 1, "rotation": 3, "translation": 3}


class CameraRefinement(nn.Module):
    """A calibration correction per training camera, each part starting at zero.

    The corrected camera of a frame with intrinsics K and world-to-camera [R | t]:
    ``K'`` has the principal point moved by ``principal`` and the focal lengths scaled by
    exp(``focal``); ``[R' | t'] = [ΔR | Δt]·[R | t]`` with ΔR = exp(``rotation``) and Δt =
    ``translation``. Rendering through it is rendering, through the frame's own camera, the
    Gaussians moved by x ↦ Rᵀ(M(ΔR(Rx + t) + Δt) − t), M = K⁻¹K' (a camera-space scale and
    shear that keeps depth): exact for the means, and for the projected covariances to the
    first order the splatting itself uses, so every rasterizer backend trains it through the
    gradients it already has. Only the SH view direction is taken from the frame's camera
    centre (a difference below a milliradian for these corrections).

    Args:
        cameras: the camera indices of the train split.
    """

    def __init__(self, cameras: list[int]):
        super().__init__()
        self.cameras = sorted(set(cameras))
        self.rows = {c: i for i, c in enumerate(self.cameras)}
        C = len(self.cameras)
        self.parts = nn.ParameterDict({k: nn.Parameter(torch.zeros(C, w, device="cpu")) for k, w in CAMERA_PARTS.items()})  # cpu: moved with the avatar

    def groups(self, lr: dict[str, float]) -> list[dict[str, Any]]:
        return [{"params": [self.parts[k]], "lr": lr.get(k, 0.0), "name": f"cameras.{k}"} for k in CAMERA_PARTS]

    def _parts(self, camera: int) -> dict[str, Tensor] | None:
        row = self.rows.get(camera)
        return None if row is None else {k: v[row] for k, v in self.parts.items()}

    def correct(self, gs: Gaussians, frame: Frame) -> Gaussians:
        """``gs`` moved so that the frame's own camera sees them as the corrected camera would."""
        p = self._parts(frame.camera)
        if p is None:
            return gs
        like = gs.means
        K = torch.tensor(frame.K, dtype=like.dtype, device=like.device)  # the frame's numpy camera, copied
        w2c = torch.tensor(frame.w2c, dtype=like.dtype, device=like.device)
        R, t = w2c[:3, :3], w2c[:3, 3]
        scale = torch.exp(p["focal"][0])
        zero, one = like.new_zeros(()), like.new_ones(())
        M = torch.stack([torch.stack([scale, zero, p["principal"][0] / K[0, 0]]),
                         torch.stack([zero, scale, p["principal"][1] / K[1, 1]]),
                         torch.stack([zero, zero, one])])  # [3, 3]  fmt: skip
        dR = axis_angle_to_rotmat(p["rotation"])
        A = R.T @ M @ dR @ R  # [3, 3]
        b = R.T @ (M @ (dR @ t + p["translation"]) - t)
        return CovarianceGaussians(means=gs.means @ A.T + b, covars=A @ gs.covariances() @ A.T,
                                   opacities=gs.opacities, sh=gs.sh, sh_frames=gs.sh_frames)  # fmt: skip

    def corrected(self, frame: Frame) -> Frame:
        """``frame`` with its camera's corrected calibration (itself where none was learned)."""
        p = self._parts(frame.camera)
        if p is None:
            return frame
        p = {k: v.detach().cpu().double().numpy() for k, v in p.items()}
        K = frame.K.astype(np.float64).copy()
        K[:2, 2] += p["principal"]
        K[0, 0] *= np.exp(p["focal"][0])
        K[1, 1] *= np.exp(p["focal"][0])
        dT = np.eye(4)
        dT[:3, :3] = axis_angle_to_rotmat(torch.as_tensor(p["rotation"], device="cpu")).numpy()  # cpu: numpy frames
        dT[:3, 3] = p["translation"]
        w2c = dT @ frame.w2c.astype(np.float64)
        return dataclasses.replace(frame, K=K.astype(frame.K.dtype), w2c=w2c.astype(frame.w2c.dtype))


def refinement_state(poses: PoseRefinement | None, cameras: CameraRefinement | None) -> dict[str, Any]:
    """The learned capture parameters as a checkpoint stores them (CPU tensors)."""
    state: dict[str, Any] = {}
    if poses is not None:
        table = poses.table()
        # values: the dataset's form, what loading a run applies; stored: the learned tensors, for a resume
        state["poses"] = {"timesteps": torch.tensor(poses.timesteps, dtype=torch.long, device="cpu"),  # cpu: checkpoint data
                          "values": {n: torch.as_tensor(np.stack([table[t][n] for t in poses.timesteps]), device="cpu")  # cpu: checkpoint data
                                     for n in poses.names},
                          "stored": {k: v.detach().cpu() for k, v in poses.values.items()}}  # fmt: skip
    if cameras is not None:
        state["cameras"] = {"index": torch.tensor(cameras.cameras, dtype=torch.long, device="cpu"),  # cpu: checkpoint data
                            **{k: v.detach().cpu() for k, v in cameras.parts.items()}}  # fmt: skip
    return state


@dataclass
class LearnedCapture:
    """A loaded run's refinement: learned body parameters by timestep and camera corrections.

    Attributes:
        poses: unbatched learned parameters of the refined timesteps. {timestep: {name: [k]}}
        cameras: the correction of the refined cameras, or None.
    """

    poses: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    cameras: CameraRefinement | None = None

    def params(self, timestep: int, given: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The dataset's parameters ``given`` of ``timestep`` with the learned ones in place."""
        learned = self.poses.get(timestep, {})
        return {**given, **{k: v.astype(given[k].dtype).reshape(given[k].shape) for k, v in learned.items()}}

    def frame(self, frame: Frame) -> Frame:
        return frame if self.cameras is None else self.cameras.corrected(frame)


def learned_capture(state: dict[str, Any], where: str) -> LearnedCapture:
    """The :class:`LearnedCapture` of a checkpoint's ``refinement`` (:func:`refinement_state`; may be empty).

    Args:
        state: the checkpoint's ``refinement`` entry.
        where: the checkpoint, for messages.
    """
    learned = LearnedCapture()
    if "poses" in state:
        timesteps = [int(t) for t in state["poses"]["timesteps"]]
        for name, values in state["poses"]["values"].items():
            if values.ndim != 2 or values.shape[0] != len(timesteps):
                raise AvatarkitError(f"{where}: refined poses '{name}' must be [{len(timesteps)}, k], got {list(values.shape)}")
            for i, t in enumerate(timesteps):
                learned.poses.setdefault(t, {})[name] = values[i].numpy()
    if "cameras" in state:
        cams = state["cameras"]
        learned.cameras = CameraRefinement([int(c) for c in cams["index"]])
        try:
            learned.cameras.load_state_dict({f"parts.{k}": cams[k] for k in CAMERA_PARTS})
        except (KeyError, RuntimeError) as exc:
            raise AvatarkitError(f"{where}: refined cameras do not fit: {' '.join(str(exc).split())}") from exc
    return learned
