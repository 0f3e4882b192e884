"""SMPL body model (1.0 / 1.1 files, neutral, female or male)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from avatarkit.body_models import model_file
from avatarkit.body_models.base import (
    BODY_MODELS, BodyModelOutput, BodyParameter, LinearBlendModel, batch_size_of, like, pose_rotmats, rotations,
)  # fmt: skip

JOINT_NAMES = [
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hand", "right_hand",
]  # fmt: skip
_OFFICIAL_NAMES = {
    "neutral": ["basicmodel_neutral_lbs_10_207_0_v1.1.0.pkl", "basicModel_neutral_lbs_10_207_0_v1.0.0.pkl"],
    "female": ["basicmodel_f_lbs_10_207_0_v1.1.0.pkl", "basicModel_f_lbs_10_207_0_v1.0.0.pkl"],
    "male": ["basicmodel_m_lbs_10_207_0_v1.1.0.pkl", "basicmodel_m_lbs_10_207_0_v1.0.0.pkl"],
}


@BODY_MODELS.register("smpl")
class Smpl(LinearBlendModel):
    """SMPL: 24 joints, shape blendshapes and pose correctives."""

    @dataclass(frozen=True)
    class Config:
        """Args:
        model_path: an SMPL ``.pkl``/``.npz`` or a folder holding one.
        gender: ``neutral``, ``female`` or ``male``; picks the file inside a folder.
        num_betas: shape components used (at most what the file holds).
        """

        model_path: Optional[str] = None  # None: the file the dataset ships (synthetic subjects do)
        gender: str = "neutral"
        num_betas: int = 10

    def __init__(self, cfg: "Smpl.Config"):
        g = cfg.gender.lower()
        names = [f"SMPL_{g.upper()}.pkl", f"SMPL_{g.upper()}.npz", *_OFFICIAL_NAMES.get(g, [])]
        path = model_file.resolve(cfg.model_path, "smpl", names)
        data = model_file.load_model_file(path, num_joints=len(JOINT_NAMES))
        self.num_betas = min(cfg.num_betas, data["shapedirs"].shape[-1])
        super().__init__(data, data["shapedirs"][..., : self.num_betas], JOINT_NAMES)
        self.cfg = cfg
        self.path = path

    def parameters_spec(self) -> tuple[BodyParameter, ...]:
        return (BodyParameter("betas", "shape", self.num_betas), *rotations("global_orient"),
                BodyParameter("body_pose", "pose", 69), BodyParameter("transl", "translation", 3))  # fmt: skip

    def forward(
        self,
        betas: Optional[Tensor] = None,
        global_orient: Optional[Tensor] = None,
        body_pose: Optional[Tensor] = None,
        transl: Optional[Tensor] = None,
    ) -> BodyModelOutput:
        """Poses the body. Missing arguments are zeros; batch-1 arguments broadcast.

        Args:
            betas: shape coefficients. [B, num_betas]
            global_orient: pelvis rotation, axis-angle [B, 3] or matrix [B, 3, 3].
            body_pose: the other 23 joints, axis-angle [B, 69] or matrices [B, 23, 3, 3].
            transl: translation. [B, 3]
        """
        B = batch_size_of(betas, global_orient, body_pose, transl)
        t = self.v_template
        rot_mats = torch.cat([pose_rotmats(t, B, global_orient, 1, "global_orient"),
                              pose_rotmats(t, B, body_pose, 23, "body_pose")], 1)  # [B, 24, 3, 3]  fmt: skip
        return self._lbs(like(t, B, betas, self.num_betas, "betas"), rot_mats, like(t, B, transl, 3, "transl"))
