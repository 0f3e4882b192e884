"""The body-model interface and the shared linear-blend-skinned core of SMPL and FLAME.

A body model maps batched shape, pose, expression and translation tensors to posed
vertices, joints and per-joint skinning transforms. It holds buffers only (the ``cage``
entry is the one exception, see there); every per-subject quantity comes in as a tensor.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Sequence

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from avatarkit.body_models import lbs
from avatarkit.body_models.regions import REGIONS_KEY
from avatarkit.errors import AvatarkitError
from avatarkit.registry import Registry


@dataclass
class BodyModelOutput:
    """What every body model returns.

    Attributes:
        vertices: posed vertices, translation included. [B, V, 3]
        joints: posed joints, the body's own joints first, then any extra points. [B, J', 3]
        joint_transforms: relative skinning transforms (rest-shaped point → posed point,
            translation included): what linear blend skinning blends. [B, J, 4, 4]
        v_shaped: rest pose with shape (and expression) blendshapes, before pose
            correctives. [B, V, 3]
        landmarks: facial landmarks where the model has an embedding, else None. [B, L, 3]
    """

    vertices: Tensor
    joints: Tensor
    joint_transforms: Tensor
    v_shaped: Tensor
    landmarks: Optional[Tensor] = None


#: What a body-model argument describes. ``shape`` arguments are the subject's own (one
#: value for a whole sequence); the others change from frame to frame.
PARAMETER_KINDS = ("shape", "expression", "pose", "translation", "offset")


@dataclass(frozen=True)
class BodyParameter:
    """One keyword argument of a body model's ``forward``, as one frame stores it.

    Attributes:
        name: the keyword (smplx names: ``betas``, ``global_orient``, ``body_pose`` ...).
        kind: one of :data:`PARAMETER_KINDS`.
        size: numbers per frame in the stored layout (axis-angle for rotations; a
            ``static_offset`` may cover fewer vertices). [size]
    """

    name: str
    kind: str
    size: int


class BodyModel(nn.Module):
    """Base of every body model.

    Subclasses register ``faces`` [F,3] long, ``lbs_weights`` [V,J], ``parents`` [J] long,
    ``v_template`` [V,3] and ``vertex_regions`` ([V] long labels of ``regions.REGIONS``,
    or None where the model has none) as buffers, set ``joint_names`` and declare the
    arguments ``forward`` takes in :meth:`parameters_spec`.
    """

    joint_names: list[str]
    vertex_regions: Optional[Tensor]

    def parameters_spec(self) -> tuple[BodyParameter, ...]:
        """Every keyword argument ``forward`` takes, in its order."""
        raise NotImplementedError(f"{type(self).__name__} does not declare its parameters")

    def parameter_names(self) -> list[str]:
        return [p.name for p in self.parameters_spec()]

    def shape_names(self) -> list[str]:
        """The arguments that hold the subject's shape (``betas``; Anny's phenotypes too)."""
        return [p.name for p in self.parameters_spec() if p.kind == "shape"]

    def parameter_size(self, name: str) -> int:
        """Numbers per frame of argument ``name``; 0 where the model does not take it."""
        return next((p.size for p in self.parameters_spec() if p.name == name), 0)

    @classmethod
    def for_dataset(cls, cfg: dict[str, Any], body_kind: str, model_path: Optional[str]) -> dict[str, Any]:
        """The entry's config for a dataset: ``model_path`` defaults to the file it ships.

        Args:
            cfg: the ``body_model`` config (with ``name``).
            body_kind: the dataset's ``flame`` or ``smpl``.
            model_path: the model file the dataset ships, or None.
        """
        cfg = dict(cfg)
        if not cfg.get("model_path"):
            if model_path is None:
                raise AvatarkitError(
                    f"body_model '{cfg['name']}' needs body_model.model_path: the dataset ships no model file"
                )
            cfg["model_path"] = str(model_path)
        return cfg

    @property
    def num_joints(self) -> int:
        return int(self.parents.shape[0])

    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])


BODY_MODELS: Registry[BodyModel] = Registry("body_model", BodyModel)


def rotations(*names: str) -> tuple[BodyParameter, ...]:
    """One-joint axis-angle pose arguments (``global_orient``, FLAME's ``jaw_pose`` ...)."""
    return tuple(BodyParameter(n, "pose", 3) for n in names)


def batch_size_of(*tensors: Optional[Tensor]) -> int:
    """The batch size of the given arguments (1 where none is given)."""
    sizes = {int(t.shape[0]) for t in tensors if t is not None}
    sizes.discard(1)
    if len(sizes) > 1:
        raise AvatarkitError(f"body model arguments have different batch sizes {sorted(sizes)}")
    return sizes.pop() if sizes else 1


def like(template: Tensor, batch: int, t: Optional[Tensor], width: int, name: str) -> Tensor:
    """A [B, width] argument, zeros where missing, broadcast from batch 1."""
    if t is None:
        return template.new_zeros(batch, width)
    if t.dim() != 2 or t.shape[1] != width:
        raise AvatarkitError(f"'{name}' must be [B, {width}], got {list(t.shape)}")
    return t.to(template.dtype).expand(batch, width)


def pose_rotmats(template: Tensor, batch: int, pose: Optional[Tensor], n: int, name: str) -> Tensor:
    """Rotation matrices of a pose given as axis-angle or as matrices.

    Args:
        template: a buffer whose dtype and device the result takes.
        batch: batch size.
        pose: axis-angle [B, 3n] (or [B, n, 3]) or rotation matrices [B, n, 3, 3]
            (or [B, 3, 3] for one joint); None for the rest pose.
        n: number of joints the argument covers.
        name: argument name, for messages.

    Returns:
        Rotation matrices. [B, n, 3, 3]
    """
    if pose is None:
        eye = torch.eye(3, dtype=template.dtype, device=template.device)
        return eye.expand(batch, n, 3, 3)
    pose = pose.to(template.dtype)
    per_item = pose[0].numel() if pose.shape[0] else 0
    # 9n numbers per item can only be matrices and 3n only axis-angle, so no flag is needed.
    if per_item == 9 * n and pose.shape[-2:] == (3, 3):
        return pose.reshape(-1, n, 3, 3).expand(batch, n, 3, 3)
    if per_item == 3 * n:
        return lbs.rodrigues(pose.reshape(-1, n, 3)).expand(batch, n, 3, 3)
    raise AvatarkitError(
        f"'{name}' must be axis-angle [B, {3 * n}] or rotation matrices [B, {n}, 3, 3], got {list(pose.shape)}"
    )


class LinearBlendModel(BodyModel):
    """SMPL-style model: blendshapes, joint regression, pose correctives, LBS.

    Buffers are stored pre-arranged for one matmul each: blendshapes as [C, V·3], joints
    as a template plus per-coefficient joint offsets (the regressor applied to the
    blendshapes once here instead of to the shaped mesh every call).

    Args:
        data: arrays of a model file (``v_template``, ``f``, ``weights``, ``posedirs``,
            ``J_regressor`` dense, ``kintree_table``).
        shapedirs: the blendshapes the coefficients drive, shape then expression. [V, 3, C]
        joint_names: one name per joint.
    """

    def __init__(self, data: dict[str, np.ndarray], shapedirs: np.ndarray, joint_names: Sequence[str]):
        super().__init__()
        v_template = torch.as_tensor(data["v_template"], dtype=torch.float64)  # [V, 3]; cpu: load-time buffer, moved by .to(device)
        dirs = torch.as_tensor(shapedirs, dtype=torch.float64)  # [V, 3, C]; cpu: load-time buffer, moved by .to(device)
        regressor = torch.as_tensor(data["J_regressor"], dtype=torch.float64)  # [J, V]; cpu: load-time buffer, moved by .to(device)
        posedirs = torch.as_tensor(data["posedirs"], dtype=torch.float64)  # [V, 3, P]; cpu: load-time buffer, moved by .to(device)
        V = v_template.shape[0]
        parents = torch.as_tensor(data["kintree_table"][0].astype(np.int64))  # cpu: load-time buffer, moved by .to(device)
        parents[0] = -1
        self.joint_names = list(joint_names)
        self.register_buffer("faces", torch.as_tensor(data["f"].astype(np.int64)), persistent=False)  # cpu: load-time buffer, moved by .to(device)
        self.register_buffer("parents", parents, persistent=False)
        self.set_data(
            v_template=v_template,
            lbs_weights=torch.as_tensor(data["weights"], dtype=torch.float64),  # [V, J]; cpu: load-time buffer, moved by .to(device)
            shapedirs=dirs.reshape(V * 3, -1).T.contiguous(),  # [C, V*3]
            posedirs=posedirs.reshape(V * 3, -1).T.contiguous(),  # [P, V*3]
            J_template=regressor @ v_template,  # [J, 3]
            J_dirs=torch.einsum("jv,vkc->cjk", regressor, dirs).reshape(dirs.shape[-1], -1),  # [C, J*3]
            J_regressor=regressor,  # [J, V]
        )
        self._levels = lbs.tree_levels(parents)
        self._order = lbs.level_order(self._levels)
        regions = data.get(REGIONS_KEY)  # optional; its shape is checked where the file is loaded
        regions = None if regions is None else torch.as_tensor(np.asarray(regions).astype(np.int64))  # cpu: load-time buffer, moved by .to(device)
        self.register_buffer("vertex_regions", regions, persistent=False)  # [V] or None
        # Files without pose correctives (zeros) skip the largest matmul of the forward pass.
        self.has_pose_correctives = bool(posedirs.abs().max() > 0)

    def set_data(self, **arrays: Tensor) -> None:
        """Registers float64 arrays as float32 buffers, keeping the float64 originals.

        The buffers are not persistent: the model file is the source of truth, so
        checkpoints do not carry tens of megabytes of blendshapes.
        """
        masters = self.__dict__.setdefault("_masters", {})
        for name, value in arrays.items():
            masters[name] = value.detach().to("cpu", torch.float64)
            self.register_buffer(name, value.to(torch.float32), persistent=False)

    def _apply(self, fn, recurse=True):  # type: ignore[no-untyped-def]
        # Converting float32 buffers to float64 would keep their float32 rounding; the
        # float64 originals are restored instead so a float64 model matches the file exactly.
        super()._apply(fn, recurse)
        device = self.v_template.device
        for name, master in self.__dict__.get("_masters", {}).items():
            if getattr(self, name).dtype == torch.float64:
                setattr(self, name, master.to(device))
        self._levels = [(ids.to(device), pos.to(device)) for ids, pos in self._levels]
        self._order = self._order.to(device)
        return self

    def _lbs(self, coeffs: Tensor, rot_mats: Tensor, transl: Tensor, offset: Optional[Tensor] = None) -> BodyModelOutput:
        """Shape, pose and skin the mesh.

        Args:
            coeffs: blendshape coefficients, shape then expression. [B, C]
            rot_mats: local rotations of every joint. [B, J, 3, 3]
            transl: global translation. [B, 3]
            offset: per-vertex rest offsets added with the blendshapes (the joints are
                regressed from the offset mesh), or None. [B, V, 3]
        """
        B, J = rot_mats.shape[:2]
        v_shaped = self.v_template + (coeffs @ self.shapedirs).view(B, -1, 3)  # [B, V, 3]
        joints = self.J_template + (coeffs @ self.J_dirs).view(B, J, 3)  # [B, J, 3]
        if offset is not None:
            v_shaped = v_shaped + offset
            joints = joints + torch.einsum("jv,bvk->bjk", self.J_regressor, offset)  # [B, J, 3]
        v_posed = v_shaped
        if self.has_pose_correctives:
            eye = torch.eye(3, dtype=rot_mats.dtype, device=rot_mats.device)
            pose_feature = (rot_mats[:, 1:] - eye).reshape(B, -1)  # [B, (J-1)*9]
            v_posed = v_shaped + (pose_feature @ self.posedirs).view(B, -1, 3)  # [B, V, 3]
        posed_joints, A = lbs.kinematic_chain(rot_mats, joints, self.parents, self._levels, self._order)
        vertices = lbs.skin(v_posed, self.lbs_weights, A) + transl[:, None]  # [B, V, 3]
        A = A + F.pad(transl[:, None, :, None], (3, 0, 0, 1))  # translation into column 3: [B, J, 4, 4]
        return BodyModelOutput(vertices, posed_joints + transl[:, None], A, v_shaped)
