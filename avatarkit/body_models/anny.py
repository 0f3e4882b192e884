"""Anny: the free MakeHuman-based parametric human (optional dependency ``avatarkit[anny]``).

Full body (13,718 vertices, 104 bones, phenotype parameters) or head (4,538 vertices, 64
bones, 52 ARKit-style facial actions). Outputs are rotated into the SMPL/FLAME frame
(y up, facing +z, metres) so every body model shares one convention. Anny's own
assets under ``topology="smpl"/"smplx"`` are non-commercial downloads and are never used.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor
from torch.nn import functional as F

from avatarkit.body_models import anny_files
from avatarkit.body_models.base import BODY_MODELS, BodyModel, BodyModelOutput, batch_size_of, like, pose_rotmats
from avatarkit.errors import AvatarkitError

_TOPOLOGIES = {"body": {}, "head": {"rig": "makehuman-head", "topology": "head"}}


@BODY_MODELS.register("anny")
class Anny(BodyModel):
    """Anny, posed by per-bone rotations, shaped by phenotypes and local changes."""

    @dataclass(frozen=True)
    class Config:
        """Args:
        topology: ``body`` (full body) or ``head``.
        facial_actions: enables the 52 facial actions (head; ``expression`` input).
        local_changes: Anny's local shape changes: ``none``, ``default`` or ``all``
            (each new combination builds its own Anny cache once).
        model_path: unused (Anny ships its data); accepted so configs can swap models.
        """

        topology: str = "body"
        facial_actions: bool = False
        local_changes: str = "none"
        model_path: str = ""

    def __init__(self, cfg: "Anny.Config"):
        super().__init__()
        if cfg.topology not in _TOPOLOGIES:
            raise AvatarkitError(f"anny: topology must be one of {sorted(_TOPOLOGIES)}, got {cfg.topology!r}")
        anny_files.configure_cache()
        try:
            import anny
        except ImportError as exc:
            raise AvatarkitError("body model 'anny' needs the optional package: pip install 'avatarkit[anny]'") from exc
        kwargs = dict(_TOPOLOGIES[cfg.topology], local_changes=cfg.local_changes,
                      facial_actions="all" if cfg.facial_actions else "none")  # fmt: skip
        self.model = anny.Anny(**kwargs).float()
        self.cfg = cfg
        self.joint_names = list(self.model.bone_labels)
        self.phenotype_labels = list(self.model.phenotype_labels)
        self.local_change_labels = list(self.model.local_change_labels or [])
        self.expression_labels = list(self.model.facial_action_labels or [])
        frame = torch.as_tensor(anny_files.FRAME, dtype=torch.float32)
        self.register_buffer("frame", frame, persistent=False)
        self.register_buffer("faces", self.model.faces.long(), persistent=False)
        self.register_buffer("parents", torch.as_tensor(list(self.model.bone_parents), dtype=torch.long), persistent=False)
        with torch.no_grad():  # the default person (all phenotypes 0.5), not Anny's raw template
            rest = self.model(phenotype_kwargs=torch.full((1, len(self.phenotype_labels)), 0.5))["rest_vertices"][0]
        self.register_buffer("v_template", rest @ frame.T, persistent=False)
        weights = torch.as_tensor(anny_files.dense_weights(self.model), dtype=torch.float32)
        self.register_buffer("lbs_weights", weights, persistent=False)  # [V, J]

    def forward(
        self,
        phenotype: Optional[Tensor] = None,
        local_changes: Optional[Tensor] = None,
        expression: Optional[Tensor] = None,
        global_orient: Optional[Tensor] = None,
        body_pose: Optional[Tensor] = None,
        transl: Optional[Tensor] = None,
    ) -> BodyModelOutput:
        """Poses Anny. Missing arguments are Anny's defaults (phenotypes 0.5, the rest zero).

        Args:
            phenotype: ``phenotype_labels`` values in [0, 1]. [B, 6]
            local_changes: ``local_change_labels`` values in [-1, 1]. [B, L]
            expression: ``expression_labels`` (facial action) strengths in [0, 1]. [B, 52]
            global_orient: root-bone rotation relative to its rest pose, in the bone's own
                frame, axis-angle [B, 3] or [B, 3, 3].
            body_pose: the other bones' rotations, likewise, axis-angle [B, 3(J-1)] or
                [B, J-1, 3, 3].
            transl: translation in the SMPL frame. [B, 3]
        """
        B = batch_size_of(phenotype, local_changes, expression, global_orient, body_pose, transl)
        t, J = self.v_template, self.num_joints
        rot = torch.cat([pose_rotmats(t, B, global_orient, 1, "global_orient"),
                         pose_rotmats(t, B, body_pose, J - 1, "body_pose")], 1)  # [B, J, 3, 3]  fmt: skip
        delta = torch.zeros(B, J, 4, 4, dtype=t.dtype, device=t.device)
        delta[..., :3, :3] = rot
        delta[..., 3, 3] = 1
        n_pheno = len(self.phenotype_labels)
        pheno = t.new_full((B, n_pheno), 0.5) if phenotype is None else like(t, B, phenotype, n_pheno, "phenotype")
        out = self.model(
            pose_parameters=delta,
            pose_parameterization="local-bone",  # rotations relative to the rest pose: zero = rest
            phenotype_kwargs=pheno,
            local_changes_kwargs=like(t, B, local_changes, len(self.local_change_labels), "local_changes"),
            facial_actions=like(t, B, expression, len(self.expression_labels), "expression"),
        )
        # Anny takes the root's delta as its world pose; left-multiplying every bone by the
        # rest root pose makes it a rotation about the rest root instead (zero pose = rest).
        root = out["rest_bone_poses"][:, :1]  # [B, 1, 4, 4]
        poses = root @ out["bone_poses"]  # [B, J, 4, 4]
        A = poses @ torch.linalg.inv(out["rest_bone_poses"])  # rest → posed, Anny frame [B, J, 4, 4]
        frame4 = torch.block_diag(self.frame, torch.ones(1, dtype=t.dtype, device=t.device))  # [4, 4]
        transl = like(t, B, transl, 3, "transl")
        A = frame4 @ A @ frame4.T + F.pad(transl[:, None, :, None], (3, 0, 0, 1))  # SMPL frame, translated
        moved = out["vertices"] @ root[:, 0, :3, :3].transpose(1, 2) + root[:, :, :3, 3]  # [B, V, 3]
        vertices = moved @ self.frame.T + transl[:, None]  # [B, V, 3]
        joints = poses[..., :3, 3] @ self.frame.T + transl[:, None]  # bone heads [B, J, 3]
        return BodyModelOutput(vertices, joints, A, out["rest_vertices"] @ self.frame.T)
