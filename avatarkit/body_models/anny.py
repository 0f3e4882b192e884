"""Anny: the free MakeHuman-based parametric human (optional dependency ``avatarkit[anny]``).

Full body (13,718 vertices, 104 bones, phenotype parameters) or head (4,538 vertices, 64
bones, 52 ARKit-style facial actions). Outputs are rotated into the SMPL/FLAME frame
(y up, facing +z, metres) so every body model shares one convention. Anny's own
assets under ``topology="smpl"/"smplx"`` are non-commercial downloads and are never used.

Two parameterisations (``params``):

* ``native``: Anny's own. Phenotypes, local changes, facial actions and one rotation per
  bone relative to its rest pose, in the bone's rest frame (zero = the rest mesh); the
  joints are Anny's bones.
* ``smpl`` / ``flame`` (classes ``AnnySmpl``, ``AnnyFlame``): the smplx arguments of a
  dataset made for SMPL or FLAME. Each SMPL/FLAME joint owns a group of Anny bones
  (``anny_files.SMPL_GROUPS``, ``FLAME_GROUPS``), and the model takes that layout: its
  joints (24 or 5), kinematic tree and the groups' summed skinning weights, as the
  Anny-derived model files hold them. A joint's rotation R (smplx: about the joint, in
  world-aligned axes) becomes the delta of each bone that starts its group, in that
  bone's rest frame: ``D_b = P_b⁻¹ [R | (I - R) j] P_b`` with ``P_b = [B_b | h_b]`` the
  bone's rest pose and j the joint (``D_b = B_bᵀ R B_b`` for a bone whose head is the
  joint; the translation keeps groups with several first bones, toes and fingers,
  turning about the joint); the group's other bones keep identity deltas and follow.
  Anny's forward kinematics then gives every bone of a group the group's transform.

What the mapped parameters mean for Anny:

* ``betas``: where the dataset's model file (``model_path``) has Anny's vertex count it
  is Anny-derived, and its shape blendshapes (principal components of Anny shapes on
  the same vertices) and joint regressor are used: the rest shape is Anny's default
  person plus ``betas · shapedirs``, the joints are regressed from it. Elsewhere betas
  are ignored (the joints are the groups' Anny bone heads) and the avatar's own
  parameters take up the subject's shape. The blendshapes approximate Anny's shape
  space and are not its phenotypes; a gendered file's template is not Anny's default
  person (phenotype 0.5), so only neutral files are reproduced exactly.
* ``expression``: component i is the strength of facial action
  ``anny_files.expression_actions()[i]``; components past them are ignored.
* ``static_offset`` (FLAME data): added to the rest shape where it has Anny's vertex
  count, else ignored (it belongs to another mesh).
* flame: the head is placed as in the Anny-derived FLAME file, the default person's
  ``head`` bone head at the origin.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F

from avatarkit.body_models import model_file
from avatarkit.body_models.files import anny as anny_files
from avatarkit.body_models.base import (
    BODY_MODELS, BodyModel, BodyModelOutput, BodyParameter, batch_size_of, like, pose_rotmats, rotations,
)  # fmt: skip
from avatarkit.body_models.flame import flame_parameters
from avatarkit.body_models.lbs import skin
from avatarkit.errors import AvatarkitError

_TOPOLOGIES = {"body": {}, "head": {"rig": "makehuman-head", "topology": "head"}}
_PARAMS = ("auto", "native", "smpl", "flame")
#: Topology of each mapped parameterisation.
_LAYOUT_TOPOLOGY = {"smpl": "body", "flame": "head"}


@BODY_MODELS.register("anny")
class Anny(BodyModel):
    """Anny, posed by per-bone rotations or by SMPL/FLAME parameters, shaped by phenotypes."""

    @dataclass(frozen=True)
    class Config:
        """Args:
        params: ``native``, ``smpl`` or ``flame`` (see the module docstring); ``auto``
            is the dataset's kind in a run, ``native`` elsewhere.
        topology: ``body``, ``head`` or ``auto`` (head for ``params=flame``, else body).
        facial_actions: enables the 52 facial actions (``expression``); None: on for
            ``params=flame``, off otherwise.
        local_changes: Anny's local shape changes: ``none``, ``default`` or ``all``
            (each new combination builds its own Anny cache once).
        model_path: the dataset's SMPL/FLAME file; used by ``params=smpl/flame`` where it
            has Anny's vertex count (Anny ships its own data).
        """

        params: str = "auto"
        topology: str = "auto"
        facial_actions: Optional[bool] = None
        local_changes: str = "none"
        model_path: Optional[str] = None

    @classmethod
    def for_dataset(cls, cfg: dict[str, Any], body_kind: str, model_path: Optional[str]) -> dict[str, Any]:
        """Resolves ``auto`` to the dataset's kind and takes its model file when it ships one."""
        cfg = dict(cfg)
        if cfg.get("params", "auto") == "auto":
            cfg["params"] = body_kind
        if not cfg.get("model_path") and model_path is not None:
            cfg["model_path"] = str(model_path)
        return cfg

    def __new__(cls, cfg: "Anny.Config") -> "Anny":
        # Each parameterisation has its own fixed, smplx-style forward signature.
        layout = {"smpl": AnnySmpl, "flame": AnnyFlame}.get(cfg.params, cls) if cls is Anny else cls
        return super().__new__(layout)

    def __init__(self, cfg: "Anny.Config"):
        super().__init__()
        params = "native" if cfg.params == "auto" else cfg.params
        if params not in _PARAMS:
            raise AvatarkitError(f"anny: params must be one of {list(_PARAMS)}, got {cfg.params!r}")
        topology = _LAYOUT_TOPOLOGY.get(params, "body") if cfg.topology == "auto" else cfg.topology
        if topology not in _TOPOLOGIES:
            raise AvatarkitError(f"anny: topology must be one of {sorted(_TOPOLOGIES)} or 'auto', got {cfg.topology!r}")
        if params in _LAYOUT_TOPOLOGY and topology != _LAYOUT_TOPOLOGY[params]:
            raise AvatarkitError(f"anny: params={params} needs topology={_LAYOUT_TOPOLOGY[params]}, got {topology!r}")
        facial = params == "flame" if cfg.facial_actions is None else bool(cfg.facial_actions)
        if params == "flame" and not facial:
            raise AvatarkitError("anny: params=flame maps FLAME expressions onto facial actions; facial_actions must be on")
        anny = anny_files.import_anny()
        kwargs = dict(_TOPOLOGIES[topology], local_changes=cfg.local_changes, facial_actions="all" if facial else "none")
        self.model = anny.Anny(**kwargs).float()
        self.cfg = cfg
        self.params, self.topology = params, topology
        self.phenotype_labels = list(self.model.phenotype_labels)
        self.local_change_labels = list(self.model.local_change_labels or [])
        self.expression_labels = list(self.model.facial_action_labels or [])
        frame = torch.as_tensor(anny_files.FRAME, dtype=torch.float32)  # cpu: load-time buffer, moved by .to(device)
        self.register_buffer("frame", frame, persistent=False)
        self.register_buffer("faces", self.model.faces.long(), persistent=False)
        with torch.no_grad():  # the default person (all phenotypes 0.5), not Anny's raw template
            rest = self.model(phenotype_kwargs=torch.full((1, len(self.phenotype_labels)), 0.5))  # cpu: the default person, built at load on the CPU model
        rest_smpl = rest["rest_vertices"][0] @ frame.T  # [V, 3]
        if params == "native":
            self.joint_names = list(self.model.bone_labels)
            self.register_buffer("parents", torch.as_tensor(list(self.model.bone_parents), dtype=torch.long), persistent=False)  # cpu: load-time buffer, moved by .to(device)
            self.register_buffer("v_template", rest_smpl, persistent=False)
            weights = torch.as_tensor(anny_files.dense_weights(self.model), dtype=torch.float32)  # cpu: load-time buffer, moved by .to(device)
            self.register_buffer("lbs_weights", weights, persistent=False)  # [V, J]
        else:
            self._map_layout(params, rest, rest_smpl, cfg.model_path or "")
        regions = anny_files.head_labels(self.model, rest_smpl.double().numpy()) if topology == "head" else (
            anny_files.body_regions(self.model, anny_files.smpl_weights(self.model)))  # fmt: skip
        self.register_buffer("vertex_regions", torch.as_tensor(regions, dtype=torch.long), persistent=False)  # [V]; cpu: load-time buffer, moved by .to(device)

    # -- the SMPL/FLAME layout ----------------------------------------------------------------

    def _map_layout(self, params: str, rest: dict[str, Tensor], rest_smpl: Tensor, model_path: str) -> None:
        """Buffers of the SMPL/FLAME layout: joint groups, their weights and joint centres."""
        from avatarkit.body_models import flame, smpl
        from avatarkit.body_models.files import FLAME_PARENTS, SMPL_PARENTS

        m = self.model
        if params == "flame":
            groups, rest_group, parents, names = anny_files.flame_groups(m), 1, FLAME_PARENTS, flame.JOINT_NAMES
            weights = anny_files.flame_weights(m)
            origin = rest["rest_bone_heads"][0, m.bone_labels.index("head")] @ self.frame.T  # [3]
        else:
            groups, rest_group, parents, names = anny_files.SMPL_GROUPS, 15, SMPL_PARENTS, smpl.JOINT_NAMES
            weights = anny_files.smpl_weights(m)
            origin = torch.zeros(3)  # cpu: load-time buffer, moved by .to(device)
        owner = anny_files.bone_owners(m, groups, rest_group)  # [K]
        bone_parents = list(m.bone_parents)
        starts = np.array([b == 0 or owner[bone_parents[b]] != owner[b] for b in range(m.bone_count)])  # [K]
        for b in np.flatnonzero(starts)[1:]:  # a group's first bones must hang from its parent group
            if owner[bone_parents[b]] != parents[owner[b]]:
                raise AvatarkitError(
                    f"anny {anny_files.import_anny().__version__}: bone {m.bone_labels[b]!r} of {params} joint "
                    f"{names[owner[b]]!r} hangs from joint {names[owner[bone_parents[b]]]!r}, not from its parent "
                    f"{names[parents[owner[b]]]!r}; this rig does not fit the {params} layout"
                )
        G = len(groups)
        heads = np.zeros((G, m.bone_count))  # joint centre = mean of the group's named bone heads
        for g, (_, named) in enumerate(groups):
            heads[g, [m.bone_labels.index(b) for b in named]] = 1.0 / len(named)
        self.joint_names = list(names)
        self.register_buffer("parents", torch.as_tensor(parents, dtype=torch.long), persistent=False)  # cpu: load-time buffer, moved by .to(device)
        self.register_buffer("bone_group", torch.as_tensor(owner, dtype=torch.long), persistent=False)  # [K]; cpu: load-time buffer, moved by .to(device)
        self.register_buffer("bone_starts", torch.as_tensor(starts), persistent=False)  # [K]; cpu: load-time buffer, moved by .to(device)
        rep = [int(np.flatnonzero(starts & (owner == g))[0]) for g in range(G)]  # one bone per group
        self.register_buffer("group_bone", torch.as_tensor(rep, dtype=torch.long), persistent=False)  # [G]; cpu: load-time buffer, moved by .to(device)
        self.register_buffer("group_heads", torch.as_tensor(heads, dtype=torch.float32), persistent=False)  # [G, K]; cpu: load-time buffer, moved by .to(device)
        self.register_buffer("origin", origin.float(), persistent=False)  # [3]
        self.register_buffer("v_template", rest_smpl - origin, persistent=False)
        self.register_buffer("lbs_weights", torch.as_tensor(weights, dtype=torch.float32), persistent=False)  # [V, G]; cpu: load-time buffer, moved by .to(device)
        self.num_expression = 0  # FLAME-layout expression components (``params=flame``)
        if self.expression_labels:
            ids = [self.expression_labels.index(a) for a in anny_files.expression_actions(m)]
            self.register_buffer("expression_ids", torch.as_tensor(ids, dtype=torch.long), persistent=False)  # cpu: load-time buffer, moved by .to(device)
            self.num_expression = len(ids)
        self._file_blendshapes(params, model_path, G)

    def _file_blendshapes(self, params: str, model_path: str, joints: int) -> None:
        """Shape blendshapes and joint regressor of an Anny-derived file (None for other files)."""
        from avatarkit.body_models.flame import shape_split

        self.register_buffer("shapedirs", None, persistent=False)  # [C, V*3]
        self.register_buffer("J_regressor", None, persistent=False)  # [G, V]
        self.model_file = None
        self.num_betas = 0  # shape components that mean something here
        if not model_path:
            return
        names = ["generic_model.pkl", "generic_model.npz"] if params == "flame" else ["SMPL_NEUTRAL.pkl", "SMPL_NEUTRAL.npz"]
        path = model_file.resolve(model_path, params, names)
        data = model_file.load_model_file(path, num_joints=joints)
        if data["v_template"].shape[0] != self.num_vertices:
            return  # not made on Anny's vertices: its shape space means nothing here
        dirs = data["shapedirs"][..., : shape_split(data, path)] if params == "flame" else data["shapedirs"]  # [V, 3, C]
        self.model_file = path
        self.shapedirs = torch.as_tensor(dirs.reshape(-1, dirs.shape[-1]).T.copy(), dtype=torch.float32)  # cpu: load-time buffer, moved by .to(device)
        self.J_regressor = torch.as_tensor(data["J_regressor"], dtype=torch.float32)  # cpu: load-time buffer, moved by .to(device)
        self.num_betas = int(dirs.shape[-1])

    # -- posing ---------------------------------------------------------------------------------

    def anny_shape(self) -> tuple[BodyParameter, ...]:
        """Anny's own shape arguments, which every layout takes."""
        return (BodyParameter("phenotype", "shape", len(self.phenotype_labels)),
                BodyParameter("local_changes", "shape", len(self.local_change_labels)))  # fmt: skip

    def parameters_spec(self) -> tuple[BodyParameter, ...]:
        return (*self.anny_shape(), BodyParameter("expression", "expression", len(self.expression_labels)),
                *rotations("global_orient"), BodyParameter("body_pose", "pose", 3 * (self.num_joints - 1)),
                BodyParameter("transl", "translation", 3))  # fmt: skip

    def forward(
        self,
        phenotype: Optional[Tensor] = None,
        local_changes: Optional[Tensor] = None,
        expression: Optional[Tensor] = None,
        global_orient: Optional[Tensor] = None,
        body_pose: Optional[Tensor] = None,
        transl: Optional[Tensor] = None,
    ) -> BodyModelOutput:
        """Poses Anny (``params=native``). Missing arguments are Anny's defaults (phenotypes 0.5, the rest zero).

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
        pheno, local = self._shape_inputs(phenotype, local_changes, B)
        facial = like(self.v_template, B, expression, len(self.expression_labels), "expression")
        return self._forward_native(pheno, local, facial, global_orient, body_pose, transl, B)

    def _shape_inputs(self, phenotype: Optional[Tensor], local_changes: Optional[Tensor], B: int) -> tuple[Tensor, Tensor]:
        """Phenotypes (default 0.5) and local changes (default 0). [B, 6], [B, L]"""
        t, n = self.v_template, len(self.phenotype_labels)
        pheno = t.new_full((B, n), 0.5) if phenotype is None else like(t, B, phenotype, n, "phenotype")
        return pheno, like(t, B, local_changes, len(self.local_change_labels), "local_changes")

    def _forward_native(self, pheno: Tensor, local: Tensor, facial: Tensor, global_orient: Optional[Tensor],
                        body_pose: Optional[Tensor], transl: Optional[Tensor], B: int) -> BodyModelOutput:  # fmt: skip
        t, J, Fr = self.v_template, self.num_joints, self.frame
        rot = torch.cat([pose_rotmats(t, B, global_orient, 1, "global_orient"),
                         pose_rotmats(t, B, body_pose, J - 1, "body_pose")], 1)  # [B, J, 3, 3]  fmt: skip
        rest = self._rest(pheno, local, facial)
        T, W = self._bone_transforms(rigid(rot, t.new_zeros(B, J, 3)), rest["rest_bone_poses"].expand(B, -1, 4, 4))
        vertices = self.model.get_skinned_vertices(rest["rest_vertices"].expand(B, -1, 3), T)  # Anny frame [B, V, 3]
        transl = like(t, B, transl, 3, "transl")
        frame4 = torch.block_diag(Fr, torch.ones(1, dtype=t.dtype, device=t.device))  # [4, 4]
        A = frame4 @ T @ frame4.T + F.pad(transl[:, None, :, None], (3, 0, 0, 1))  # SMPL frame, translated
        joints = W[..., :3, 3] @ Fr.T + transl[:, None]  # bone heads [B, J, 3]
        return BodyModelOutput(vertices @ Fr.T + transl[:, None], joints, A, rest["rest_vertices"] @ Fr.T)

    def _rest(self, pheno: Tensor, local: Tensor, facial: Tensor) -> dict[str, Tensor]:
        """Anny's rest mesh and bone poses (Anny frame) for its shape inputs."""
        coeffs = self.model._get_phenotype_blendshape_coefficients(pheno, local, facial)  # [B, C]
        return self.model.get_rest_model(coeffs)

    def _bone_transforms(self, delta: Tensor, rest_poses: Tensor) -> tuple[Tensor, Tensor]:
        """Anny's forward kinematics of bone deltas given in each bone's rest frame.

        Deltas are taken relative to the rest pose (``local-bone-world`` without reference
        orientations), the root's included, so identity deltas give the rest mesh: the
        body rig's reference orientations differ from its rest ones by a few degrees.

        Args:
            delta: per-bone rigid deltas in the bone's rest frame. [B, K, 4, 4]
            rest_poses: rest bone poses, Anny frame. [B, K, 4, 4]

        Returns:
            Skinning transforms (rest → posed) and posed bone poses, Anny frame. [B, K, 4, 4] each
        """
        from anny.utils.kinematics import forward_kinematic

        chain = (self.model.kinematic_chain_levels, self.model.kinematic_chain_indices)
        return forward_kinematic(chain, rest_poses, delta, "local-bone-world", None)

    def _facial_actions(self, expression: Optional[Tensor], B: int) -> Tensor:
        """FLAME expression coefficients as Anny facial action strengths. [B, 52] (or [B, 0])"""
        t = self.v_template
        facial = t.new_zeros(B, len(self.expression_labels))
        if expression is None:
            return facial
        if expression.dim() != 2:
            raise AvatarkitError(f"'expression' must be [B, E], got {list(expression.shape)}")
        n = min(expression.shape[1], len(self.expression_ids))
        return facial.index_copy(1, self.expression_ids[:n], expression[:, :n].to(t.dtype).expand(B, n))

    def _rest_offset(self, betas: Optional[Tensor], static_offset: Optional[Tensor], B: int) -> Optional[Tensor]:
        """What the file's shape blendshapes and a static offset add to the rest shape. [B, V, 3]"""
        t, V = self.v_template, self.num_vertices
        offset = None
        if betas is not None and self.shapedirs is not None:
            if betas.dim() != 2 or betas.shape[1] > self.shapedirs.shape[0]:
                raise AvatarkitError(
                    f"'betas' must be [B, ≤{self.shapedirs.shape[0]}] (the shape components of {self.model_file}), "
                    f"got {list(betas.shape)}"
                )
            n = betas.shape[1]
            offset = (betas.to(t.dtype) @ self.shapedirs[:n]).view(-1, V, 3).expand(B, V, 3)  # [B, V, 3]
        if static_offset is not None and static_offset[0].numel() == 3 * V:
            extra = static_offset.to(t.dtype).reshape(-1, V, 3).expand(B, V, 3)
            offset = extra if offset is None else offset + extra
        return offset

    def _forward_mapped(self, rot: Tensor, pheno: Tensor, local: Tensor, facial: Tensor,
                        offset: Optional[Tensor], transl: Tensor) -> BodyModelOutput:  # fmt: skip
        """Poses Anny's bones from the SMPL/FLAME joints' local rotations (SMPL frame).

        Args:
            rot: each layout joint's rotation about itself, world-aligned axes. [B, G, 3, 3]
            pheno, local, facial: Anny's phenotype, local-change and facial-action inputs. [B, ·]
            offset: added to the rest shape (SMPL frame), or None. [B, V, 3]
            transl: translation. [B, 3]
        """
        Fr = self.frame
        B = rot.shape[0]
        rest = self._rest(pheno, local, facial)
        P = rest["rest_bone_poses"].expand(B, -1, 4, 4)  # rest bone poses, Anny frame [B, K, 4, 4]
        v = (rest["rest_vertices"] @ Fr.T).expand(B, -1, 3)  # rest shape, SMPL frame [B, V, 3]
        if offset is not None:
            v = v + offset
        if self.J_regressor is not None:
            joints = torch.einsum("gv,bvk->bgk", self.J_regressor, v)  # [B, G, 3]
        else:
            joints = (self.group_heads @ rest["rest_bone_heads"] @ Fr.T).expand(B, -1, 3)  # [B, G, 3]
        R = Fr.T @ rot @ Fr  # the rotations in Anny's axes [B, G, 3, 3]
        j = joints @ Fr  # [B, G, 3]
        X = rigid(R, j - (R @ j[..., None])[..., 0])  # rotation about each joint [B, G, 4, 4]
        eye = torch.eye(4, dtype=X.dtype, device=X.device)
        Xb = torch.where(self.bone_starts[:, None, None], X[:, self.bone_group], eye)  # [B, K, 4, 4]
        delta = torch.where(self.bone_starts[:, None, None], rigid_inverse(P) @ Xb @ P, eye)  # bone frames [B, K, 4, 4]
        T, _ = self._bone_transforms(delta, P)  # rest → posed [B, K, 4, 4]
        A = T[:, self.group_bone]  # every bone of a group moves alike: [B, G, 4, 4]
        Rw = Fr @ A[..., :3, :3] @ Fr.T  # SMPL frame [B, G, 3, 3]
        o = self.origin
        tw = A[..., :3, 3] @ Fr.T + (Rw @ o) - o  # about the file's origin [B, G, 3]
        v_shaped = v - o  # [B, V, 3]
        vertices = skin(v_shaped, self.lbs_weights, rigid(Rw, tw)) + transl[:, None]  # [B, V, 3]
        posed_joints = (Rw @ (joints - o)[..., None])[..., 0] + tw + transl[:, None]  # [B, G, 3]
        return BodyModelOutput(vertices, posed_joints, rigid(Rw, tw + transl[:, None]), v_shaped)


class AnnySmpl(Anny):
    """Anny with SMPL's joints and smplx SMPL arguments (``params=smpl``)."""

    def parameters_spec(self) -> tuple[BodyParameter, ...]:
        return (BodyParameter("betas", "shape", self.num_betas), *rotations("global_orient"),
                BodyParameter("body_pose", "pose", 69), BodyParameter("transl", "translation", 3), *self.anny_shape())  # fmt: skip

    def forward(
        self,
        betas: Optional[Tensor] = None,
        global_orient: Optional[Tensor] = None,
        body_pose: Optional[Tensor] = None,
        transl: Optional[Tensor] = None,
        phenotype: Optional[Tensor] = None,
        local_changes: Optional[Tensor] = None,
    ) -> BodyModelOutput:
        """Poses Anny as SMPL. Missing arguments are zeros (phenotypes 0.5).

        Args:
            betas: shape coefficients of the dataset's Anny-derived file (else ignored). [B, ≤C]
            global_orient: pelvis rotation, axis-angle [B, 3] or matrix [B, 3, 3].
            body_pose: the other 23 joints, axis-angle [B, 69] or matrices [B, 23, 3, 3].
            transl: translation. [B, 3]
            phenotype: Anny's phenotypes (``phenotype_labels``) in [0, 1]. [B, 6]
            local_changes: Anny's local changes in [-1, 1]. [B, L]
        """
        B = batch_size_of(betas, global_orient, body_pose, transl, phenotype, local_changes)
        t = self.v_template
        rot = torch.cat([pose_rotmats(t, B, global_orient, 1, "global_orient"),
                         pose_rotmats(t, B, body_pose, 23, "body_pose")], 1)  # [B, 24, 3, 3]  fmt: skip
        pheno, local = self._shape_inputs(phenotype, local_changes, B)
        facial = t.new_zeros(B, len(self.expression_labels))
        return self._forward_mapped(rot, pheno, local, facial, self._rest_offset(betas, None, B), like(t, B, transl, 3, "transl"))


class AnnyFlame(Anny):
    """Anny's head with FLAME's joints and smplx FLAME arguments (``params=flame``)."""

    def parameters_spec(self) -> tuple[BodyParameter, ...]:
        return (*flame_parameters(self.num_betas, self.num_expression, self.num_vertices), *self.anny_shape())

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
        phenotype: Optional[Tensor] = None,
        local_changes: Optional[Tensor] = None,
    ) -> BodyModelOutput:
        """Poses Anny's head as FLAME. Missing arguments are zeros (phenotypes 0.5).

        Args:
            betas: shape coefficients of the dataset's Anny-derived file (else ignored). [B, ≤C]
            expression: FLAME expression coefficients, component i the strength of facial
                action ``anny_files.expression_actions()[i]``. [B, E]
            global_orient: root rotation, axis-angle [B, 3] or matrix [B, 3, 3].
            neck_pose: neck rotation, like ``global_orient``.
            jaw_pose: jaw rotation, like ``global_orient``.
            leye_pose: left eyeball rotation, like ``global_orient``.
            reye_pose: right eyeball rotation, like ``global_orient``.
            transl: translation. [B, 3]
            static_offset: per-vertex rest offsets; used only with Anny's vertex count. [B, V, 3] or [B, 3V]
            phenotype: Anny's phenotypes (``phenotype_labels``) in [0, 1]. [B, 6]
            local_changes: Anny's local changes in [-1, 1]. [B, L]
        """
        poses = (global_orient, neck_pose, jaw_pose, leye_pose, reye_pose)
        B = batch_size_of(betas, expression, transl, static_offset, phenotype, local_changes, *poses)
        t = self.v_template
        names = ("global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose")
        rot = torch.cat([pose_rotmats(t, B, p, 1, n) for p, n in zip(poses, names)], 1)  # [B, 5, 3, 3]
        pheno, local = self._shape_inputs(phenotype, local_changes, B)
        offset = self._rest_offset(betas, static_offset, B)
        return self._forward_mapped(rot, pheno, local, self._facial_actions(expression, B), offset,
                                    like(t, B, transl, 3, "transl"))  # fmt: skip


def rigid(R: Tensor, t: Tensor) -> Tensor:
    """Homogeneous transforms from rotations [..., 3, 3] and translations [..., 3]. [..., 4, 4]"""
    top = torch.cat([R, t[..., None]], -1)  # [..., 3, 4]
    bottom = top.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(*top.shape[:-2], 1, 4)
    return torch.cat([top, bottom], -2)


def rigid_inverse(T: Tensor) -> Tensor:
    """Inverse of rigid transforms, by transposition. [..., 4, 4]"""
    Rt = T[..., :3, :3].transpose(-1, -2)
    return rigid(Rt, -(Rt @ T[..., :3, 3:])[..., 0])
