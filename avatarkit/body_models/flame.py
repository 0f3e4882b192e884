"""FLAME head model (2020 and 2023 files), optionally with teeth."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from torch import Tensor

from avatarkit.body_models import model_file
from avatarkit.body_models.base import (
    BODY_MODELS, BodyModelOutput, BodyParameter, LinearBlendModel, batch_size_of, like, pose_rotmats, rotations,
)  # fmt: skip
from avatarkit.errors import AvatarkitError

#: FLAME files hold 300 shape then 100 expression components in ``shapedirs``.
SHAPE_SPACE = 300
#: Extra key with the number of shape components, for files that hold fewer than FLAME.
SHAPE_SPLIT_KEY = "avatarkit_num_betas"
JOINT_NAMES = ["global", "neck", "jaw", "left_eye", "right_eye"]


def shape_split(data: dict, path) -> int:
    """How many of ``shapedirs``' components are shape (the rest are expression)."""
    if SHAPE_SPLIT_KEY in data:
        return int(np.asarray(data[SHAPE_SPLIT_KEY]))
    total = data["shapedirs"].shape[-1]
    if total <= SHAPE_SPACE:
        raise AvatarkitError(
            f"{path}: key 'shapedirs' holds {total} components; FLAME files hold {SHAPE_SPACE} shape "
            f"then expression components (or name the shape count under '{SHAPE_SPLIT_KEY}')"
        )
    return SHAPE_SPACE


def flame_parameters(num_betas: int, num_expression: int, num_vertices: int) -> tuple[BodyParameter, ...]:
    """FLAME's arguments in smplx's order (shared by Anny's FLAME layout)."""
    return (BodyParameter("betas", "shape", num_betas), BodyParameter("expression", "expression", num_expression),
            *rotations("global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose"),
            BodyParameter("transl", "translation", 3), BodyParameter("static_offset", "offset", 3 * num_vertices))  # fmt: skip


@BODY_MODELS.register("flame")
class Flame(LinearBlendModel):
    """FLAME: a head with neck, jaw and eyeball joints, shape and expression blendshapes.

    Joints: global (root), neck, jaw, left eye, right eye.
    """

    @dataclass(frozen=True)
    class Config:
        """Args:
        model_path: a FLAME ``.pkl``/``.npz`` or a folder holding one.
        num_betas: shape components used (at most what the file holds).
        num_expression: expression components used (at most what the file holds).
        gender: picks ``FLAME_{GENDER}`` / ``{gender}_model`` inside a folder.
        teeth: adds upper (neck-skinned) and lower (jaw-skinned) teeth, see ``teeth.py``.
        landmark_path: optional ``flame_static_embedding.pkl`` for 3D landmarks.
        """

        model_path: Optional[str] = None  # None: the file the dataset ships (synthetic subjects do)
        num_betas: int = 300
        num_expression: int = 100
        gender: str = "generic"
        teeth: bool = False
        landmark_path: str = ""

    def __init__(self, cfg: "Flame.Config"):
        g = cfg.gender
        names = [f"FLAME_{g.upper()}.pkl", f"FLAME_{g.upper()}.npz", f"{g}_model.pkl", f"{g}_model.npz",
                 "generic_model.pkl", "generic_model.npz", "flame2023.pkl"]  # fmt: skip
        path = model_file.resolve(cfg.model_path, "flame", names)
        data = model_file.load_model_file(path, num_joints=len(JOINT_NAMES))
        split = shape_split(data, path)
        dirs = data["shapedirs"]
        self.num_betas = min(cfg.num_betas, split)
        self.num_expression = min(cfg.num_expression, dirs.shape[-1] - split)
        if cfg.teeth:
            from avatarkit.body_models.teeth import add_teeth

            data, dirs = add_teeth(data, dirs, split)
        used = np.concatenate([dirs[..., : self.num_betas], dirs[..., split : split + self.num_expression]], -1)
        super().__init__(data, used, JOINT_NAMES)
        self.cfg = cfg
        self.path = path
        self._landmarks(cfg.landmark_path)

    def _landmarks(self, landmark_path: str) -> None:
        """Loads FLAME's static landmark embedding (faces and barycentric coordinates)."""
        self.register_buffer("lmk_faces", None, persistent=False)
        if not landmark_path:
            return
        from avatarkit.safe_io.pickles import load_pickle

        emb = load_pickle(model_file.resolve(landmark_path, "flame landmark", ["flame_static_embedding.pkl"]))
        for key in ("lmk_face_idx", "lmk_b_coords"):
            if key not in emb:
                raise AvatarkitError(f"{landmark_path}: missing key '{key}'; found {sorted(emb)}")
        self.lmk_faces = torch.as_tensor(np.asarray(emb["lmk_face_idx"]).astype(np.int64))  # [L]; cpu: load-time buffer, moved by .to(device)
        self.set_data(lmk_bary=torch.as_tensor(np.asarray(emb["lmk_b_coords"]), dtype=torch.float64))  # [L, 3]; cpu: load-time buffer, moved by .to(device)

    def parameters_spec(self) -> tuple[BodyParameter, ...]:
        return flame_parameters(self.num_betas, self.num_expression, self.num_vertices)

    def forward(
        self,
        betas: Optional[Tensor] = None,
        expression: Optional[Tensor] = None,
        global_orient: Optional[Tensor] = None,
        neck_pose: Optional[Tensor] = None,
        jaw_pose: Optional[Tensor] = None,
        leye_pose: Optional[Tensor] = None,
        reye_pose: Optional[Tensor] = None,
        transl: Optional[Tensor] = None,
        static_offset: Optional[Tensor] = None,
    ) -> BodyModelOutput:
        """Poses the head. Missing arguments are zeros; batch-1 arguments broadcast.

        Args:
            betas: shape coefficients. [B, num_betas]
            expression: expression coefficients. [B, num_expression]
            global_orient: root rotation, axis-angle [B, 3] or matrix [B, 3, 3].
            neck_pose: neck rotation, like ``global_orient``.
            jaw_pose: jaw rotation, like ``global_orient``.
            leye_pose: left eyeball rotation, like ``global_orient``.
            reye_pose: right eyeball rotation, like ``global_orient``.
            transl: translation. [B, 3]
            static_offset: per-vertex offsets of the subject's rest shape (NeRSemble and
                GaussianAvatars fits), added with the blendshapes before the joints are
                regressed; files for the mesh without teeth are padded with zeros, as
                GaussianAvatars does. [B, V', 3] or [B, 3V'], V' ≤ V
        """
        poses = (global_orient, neck_pose, jaw_pose, leye_pose, reye_pose)
        B = batch_size_of(betas, expression, transl, static_offset, *poses)
        t = self.v_template
        coeffs = torch.cat([like(t, B, betas, self.num_betas, "betas"),
                            like(t, B, expression, self.num_expression, "expression")], -1)  # fmt: skip
        names = ("global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose")
        rot_mats = torch.cat([pose_rotmats(t, B, p, 1, n) for p, n in zip(poses, names)], 1)  # [B, 5, 3, 3]
        out = self._lbs(coeffs, rot_mats, like(t, B, transl, 3, "transl"), self._static_offset(static_offset, B))
        if self.lmk_faces is not None:
            tri = out.vertices[:, self.faces[self.lmk_faces]]  # [B, L, 3, 3]
            out.landmarks = (tri * self.lmk_bary[None, :, :, None]).sum(-2)  # [B, L, 3]
        return out

    def _static_offset(self, offset: Optional[Tensor], B: int) -> Optional[Tensor]:
        """``static_offset`` as [B, V, 3] (zero-padded over vertices it does not cover)."""
        if offset is None:
            return None
        V = self.num_vertices
        n = offset[0].numel() // 3 if offset.dim() >= 2 else 0
        if offset.dim() not in (2, 3) or offset[0].numel() != 3 * n or n > V or (offset.dim() == 3 and offset.shape[2] != 3):
            raise AvatarkitError(f"'static_offset' must be [B, V, 3] or [B, 3V] with V ≤ {V}, got {list(offset.shape)}")
        offset = offset.to(self.v_template.dtype).reshape(-1, n, 3)
        return torch.nn.functional.pad(offset, (0, 0, 0, V - n)).expand(B, V, 3)
