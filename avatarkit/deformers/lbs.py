"""Linear blend skinning of canonical Gaussians (GART, HUGS, GauHuman).

Gaussians live in a canonical pose of the subject's body (the rest pose, GART's Da-pose,
HUGS's star pose, GauHuman's big pose). Each is moved by T = Σ_j w_j·A_j·C_j⁻¹, where A_j
is joint j's skinning transform of the frame, C_j that of the canonical pose and w its
skinning weights from the configured source (``deformer.weights``, an entry of the
``weight_source`` registry in :mod:`skinning_weights`):

    μ = R·μ_c + t,   frame = R·R(q),   Σ = frame·S²·frameᵀ

with R, t the blended (not re-orthonormalised) 3×3 and translation. GART and GauHuman
render Σ as a precomputed covariance; HUGS converts the frame to a quaternion and keeps
the scale. Optional pose networks (:mod:`pose_networks`) correct the joint rotations
(GauHuman), add latent bones (GART) or per-Gaussian residuals (``pose_residual``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from torch import Tensor
from torch.nn import functional as F

from avatarkit import memory
from avatarkit.body_models.base import BodyModel, BodyModelOutput
from avatarkit.deformers.last_result import LastResult
from avatarkit.deformers import skinning_weights as sw
from avatarkit.deformers.base import DEFORMERS, Deformer
from avatarkit.deformers.neighbour_std import neighbour_std
from avatarkit.deformers.pose_networks import GaussianResidual, LatentBones, PoseRefiner, pose_features
from avatarkit.errors import AvatarkitError
from avatarkit.gaussians import SH_C0, CovarianceGaussians, Gaussians, GaussianSet, QuatScaleGaussians, inverse_sigmoid
from avatarkit.rotations import quat_to_rotmat, rotmat_to_quat

log = logging.getLogger(__name__)


def canonical_body_pose(name: str, joints: int, device: torch.device | str | None = None) -> Tensor | None:
    """The ``body_pose`` of a named canonical pose for a J-joint SMPL-style body, or None for rest.

    Angles (z axis, legs apart), as the official codes set them: GART's Da-pose ±30° at the
    hips (``body_pose[2] = π/6, body_pose[5] = −π/6``), HUGS's star ("vitruvian") pose ±1 rad
    at the hips, GauHuman's big pose ±45° at the hips and ∓30° at the ankles. They exist to
    part the legs; a body without SMPL's 24 joints (a FLAME head, native Anny) keeps its
    rest pose, and a log line says so.
    """
    if name == "rest":
        return None
    presets = {
        "da": {(1, 2): math.pi / 6, (2, 2): -math.pi / 6},
        "star": {(1, 2): 1.0, (2, 2): -1.0},
        "big": {(1, 2): math.pi / 4, (2, 2): -math.pi / 4, (7, 2): -math.pi / 6, (8, 2): math.pi / 6},
    }
    if name not in presets:
        raise AvatarkitError(f"deformer.canonical_pose must be one of {['rest', *presets]}, got {name!r}")
    if joints != 24:
        log.info("deformer.canonical_pose=%r is an SMPL pose; this body has %d joints and keeps its rest pose", name, joints)
        return None
    pose = torch.zeros(1, 23, 3, device=device)
    for (joint, axis), angle in presets[name].items():
        pose[0, joint - 1, axis] = angle
    return pose.reshape(1, -1)


def vertex_normals_and_areas(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted vertex normals [V, 3] and one third of the incident face areas [V]."""
    cross = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    normals, areas = np.zeros_like(vertices), np.zeros(len(vertices))
    for k in range(3):
        np.add.at(normals, faces[:, k], cross)
        np.add.at(areas, faces[:, k], np.linalg.norm(cross, axis=1) / 6)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(length > 1e-12, normals / np.maximum(length, 1e-12), [[0.0, 0.0, 1.0]])  # unused vertices: +z
    return normals, areas


def frames_from_normals(normals: np.ndarray) -> np.ndarray:
    """Rotations whose z axis is the given unit normal. [V, 3] → [V, 3, 3]"""
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    x = np.cross(helper, normals)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return np.stack([x, np.cross(normals, x), normals], -1)


def subdivide_to_count(vertices: np.ndarray, faces: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint-subdivides a mesh until it has ``count`` vertices (2 fewer at most).

    Whole-mesh subdivisions run while the result stays within ``count``; then the largest
    faces are split (one new vertex per edge midpoint; their unsplit neighbours keep a
    hanging vertex) until the count is reached. So SMPL's 6,890 vertices reach HUGS's
    110,210 by exactly its two subdivisions, and a finer template reaches the same count
    with the density evened out where its faces are largest.

    Args:
        vertices, faces: the mesh. [V, 3], [F, 3]
        count: target vertex count; a mesh already as large is returned unchanged.
    """
    v, f = vertices, faces
    while len(v) + len(np.unique(np.sort(trimesh.geometry.faces_to_edges(f), 1), axis=0)) <= count:
        v, f = trimesh.remesh.subdivide(v, f)
    need = count - len(v)
    if need <= 0:
        return v, f
    areas = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    order = np.argsort(-areas, kind="stable")  # largest faces first
    edges = np.sort(trimesh.geometry.faces_to_edges(f[order]), axis=1)  # [3F, 2], by face rank
    _, first = np.unique(edges, axis=0, return_index=True)
    first_face = np.sort(first // 3)  # rank of the first face using each edge, ascending
    # Splitting the m largest faces adds the edges first used by a face of rank < m.
    m = int(first_face[need]) if need < len(first_face) else len(f)
    return trimesh.remesh.subdivide(v, f, face_index=order[:m])


@DEFORMERS.register("lbs")
class LBS(Deformer):
    """Canonical Gaussians skinned by per-Gaussian weights."""

    learning_rates = {  # as each method's official code sets them (docs/methods.md)
        "weight_source.correction": 1e-4,  # GART
        "weight_source.extra": 3e-5,  # GART latent-bone weights
        "latent": 3e-5,  # GART latent-bone MLP
        "weight_source.offsets": 5e-5,  # GauHuman
        "refiner": 5e-5,  # GauHuman
        "weight_source.planes": 1e-3,  # HUGS
        "weight_source.decoder": 1e-4,  # HUGS deformation head
    }

    @dataclass(frozen=True)
    class Config:
        #: The weight source and its settings, chosen by ``deformer/weights=<name>`` (a config
        #: group of its own); a bare name is that source with its defaults.
        weights: str | Mapping[str, Any] = field(default="nearest", metadata={"group": "weights"})
        canonical_pose: str = "rest"  # rest | da (GART) | star (HUGS) | big (GauHuman)
        shape_output: str = "covariance"  # covariance (Σ = TΣTᵀ precomputed) | quaternion (blended frame → quaternion)
        sh_in_frame: bool = False  # GART: SH evaluated in each Gaussian's posed frame
        # initialisation: one Gaussian per canonical vertex, after midpoint subdivisions
        subdivisions: int = 0  # midpoint subdivisions of the canonical mesh before placing one Gaussian per vertex
        init_count: int = 0  # > 0: subdivide to this many vertices instead (the largest faces last)
        # knn (3-NN distance, isotropic) | area (disc + half thickness) | edge (½ max edge) |
        # edge_pairs (HUGS: ½ the larger distance between the first two incident edges' endpoints)
        init_scale: str = "knn"
        init_rotation: str = "identity"  # identity | normal (z = vertex normal)
        init_opacity: float = 0.1
        init_color: str | float = "random"  # random (uniform RGB) | a grey level in [0, 1]
        lbs_knn: int = 6  # HUGS: k of the top-k weight target
        lbs_loss: float = 0.0  # HUGS: λ·MSE(weights, top-k target of the k nearest vertices)
        pose_refiner: bool = False  # GauHuman
        # regularisers on the canonical Gaussians
        # GART: λ·std over each Gaussian's k nearest (itself included) of its raw quaternion,
        # scale, opacity, SH DC and higher SH coefficients
        knn_std_q: float = 0.0
        knn_std_s: float = 0.0
        knn_std_o: float = 0.0
        knn_std_color: float = 0.0
        knn_std_sh: float = 0.0
        knn_std_k: int = 3  # neighbours, the Gaussian itself included
        small_scale: float = 0.0  # GART: λ·mean(max scale²)

    #: Keys of the weight sources' settings in configs written before the sources had their
    #: own (flat keys of the deformer): old key -> (source, its key there).
    FLAT_WEIGHT_KEYS = {
        "weight_offsets": ("nearest", "offsets"),
        "voxel_resolution": ("voxel", "resolution"), "voxel_knn": ("voxel", "knn"),
        "voxel_smoothing": ("voxel", "smoothing"), "voxel_tv": ("voxel", "tv"),
        "voxel_correction": ("voxel", "magnitude"), "latent_bones": ("voxel", "latent_bones"),
        "latent_tv": ("voxel", "latent_tv"), "latent_magnitude": ("voxel", "latent_magnitude"),
        "triplane_resolution": ("triplane", "resolution"), "triplane_channels": ("triplane", "channels"),
        "triplane_prefit_steps": ("triplane", "prefit_steps"),
    }  # fmt: skip

    @classmethod
    def upgrade_config(cls, cfg: dict[str, Any]) -> dict[str, Any]:
        """A deformer config saved with flat weight keys (``voxel_resolution``, ...) in the
        current layout: the chosen source's keys move under ``weights``, the others (inert
        there) are dropped. A current config is returned unchanged."""
        flat = {k: cfg[k] for k in cls.FLAT_WEIGHT_KEYS if k in cfg}
        if not flat:
            return cfg
        cfg = {k: v for k, v in cfg.items() if k not in flat}
        source = cfg.get("weights", "nearest")
        if not isinstance(source, str):
            raise AvatarkitError(f"deformer: key(s) {sorted(flat)} moved under deformer.weights; set them there")
        moved = {new: flat[old] for old, (src, new) in cls.FLAT_WEIGHT_KEYS.items() if src == source and old in flat}
        cfg["weights"] = {"name": source, **moved}
        log.info("deformer config of an earlier version: %s moved under deformer.weights", sorted(moved))
        return cfg

    def __init__(self, cfg: Any, body: BodyModel):
        super().__init__(cfg, body)
        self._last_weights: LastResult[Tensor] = LastResult()
        choices = {"shape_output": ("covariance", "quaternion"), "init_scale": ("knn", "area", "edge", "edge_pairs"),
                   "init_rotation": ("identity", "normal")}  # fmt: skip
        for key, allowed in choices.items():
            if getattr(cfg, key) not in allowed:
                raise AvatarkitError(f"deformer.{key} must be one of {list(allowed)}, got {getattr(cfg, key)!r}")
        color = cfg.init_color
        if color != "random" and not (isinstance(color, (int, float)) and 0 <= color <= 1):
            raise AvatarkitError(f"deformer.init_color must be 'random' or a grey level in [0, 1], got {color!r}")
        if cfg.init_count < 0:
            raise AvatarkitError(f"deformer.init_count must be ≥ 0, got {cfg.init_count}")
        if cfg.init_count and cfg.subdivisions:
            raise AvatarkitError("deformer.init_count and deformer.subdivisions both set; set one of them to 0")
        weights = {"name": cfg.weights} if isinstance(cfg.weights, str) else cfg.weights
        if not isinstance(weights, Mapping):
            raise AvatarkitError(f"deformer.weights must be a weight source's name or settings, got {weights!r}")
        self.source_cls, self.source_cfg = sw.WEIGHT_SOURCES.parse(weights)
        self._prepared = False

    # -- canonical body -------------------------------------------------------------------

    def prepare(self, shape: dict[str, Tensor]) -> None:
        """Poses the subject's body in the canonical pose and builds the weight source."""
        cfg = self.cfg
        with torch.no_grad():
            pose = canonical_body_pose(cfg.canonical_pose, self.body.num_joints, self.body.v_template.device)
            canon = self.body(**shape, **({} if pose is None else {"body_pose": pose}))
            rest = self.body(**shape)
        verts = canon.vertices[0].detach().float()  # [V, 3]
        self.register_buffer("canon_vertices", verts, persistent=False)
        self.register_buffer("canon_inverse", torch.linalg.inv(canon.joint_transforms[0].detach().float()),
                             persistent=False)  # [J, 4, 4]  fmt: skip
        self.register_buffer("rest_root", rest.joints[0, 0].detach().float(), persistent=False)  # [3]
        self.tree = cKDTree(verts.double().cpu().numpy())
        W = self.body.lbs_weights.detach().float()
        J = W.shape[1]
        self.weight_source = self.source_cls(self.source_cfg, verts, W)
        parents = self.body.parents
        self.refiner = PoseRefiner(parents, rest.joints[0, :J]) if cfg.pose_refiner else None
        bones = self.weight_source.extra_bones
        self.latent = LatentBones(parents, bones) if bones else None
        self._prepared = True

    def canonical_vertices(self) -> Tensor:
        return self.canon_vertices

    def anchors(self, gaussians: GaussianSet) -> Tensor:
        _, idx = self.tree.query(gaussians["means"].detach().double().cpu().numpy())
        return torch.as_tensor(idx, dtype=torch.long, device=gaussians["means"].device)

    # -- Gaussians -------------------------------------------------------------------------

    def initial(self, rest: BodyModelOutput, sh_degree: int) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        del rest  # the canonical pose, not the rest pose, is where Gaussians start
        cfg = self.cfg
        device = self.canon_vertices.device
        v = self.canon_vertices.double().cpu().numpy()
        f = self.body.faces.cpu().numpy()
        for _ in range(cfg.subdivisions):
            v, f = trimesh.remesh.subdivide(v, f)
        if cfg.init_count:
            memory.require(memory.gaussian_state_bytes(cfg.init_count, sh_degree), f"{cfg.init_count} Gaussians",
                           "deformer.init_count")  # fmt: skip
            v, f = subdivide_to_count(v, f, cfg.init_count)
        n = len(v)
        memory.require(memory.gaussian_state_bytes(n, sh_degree), f"{n} Gaussians", "deformer.subdivisions")
        normals, areas = vertex_normals_and_areas(v, f)
        if cfg.init_scale == "knn":
            d, _ = cKDTree(v).query(v, k=4)
            s = np.sqrt((d[:, 1:] ** 2).mean(1))[:, None].repeat(3, 1)
        elif cfg.init_scale == "area":
            r = np.sqrt(areas / np.pi)
            s = np.stack([r, r, 0.5 * r], 1)
        elif cfg.init_scale == "edge_pairs":
            s = (0.5 * first_edge_pair_distance(v, f))[:, None].repeat(3, 1)
        else:
            edges = np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=-1)  # [F, 3]
            longest = np.zeros(n)
            for k in range(3):
                np.maximum.at(longest, f[:, k], np.maximum(edges[:, k], edges[:, (k + 1) % 3]))
            s = (0.5 * longest)[:, None].repeat(3, 1)
        s = np.maximum(s, 1e-5)
        rot = frames_from_normals(normals) if cfg.init_rotation == "normal" else np.eye(3)[None].repeat(n, 0)
        g = torch.Generator().manual_seed(0)
        dtype = torch.float32
        color = cfg.init_color
        if color == "random":
            colors = torch.rand(n, 1, 3, generator=g).to(device)  # cpu: drawn with the CPU generator, as on every device
        else:
            colors = torch.full((n, 1, 3), float(color), device=device)
        params = {
            "means": torch.as_tensor(v, dtype=dtype, device=device),
            "quats": rotmat_to_quat(torch.as_tensor(rot, dtype=dtype, device=device)),
            "scales": torch.as_tensor(s, dtype=dtype, device=device).log(),
            "opacities": inverse_sigmoid(torch.full((n, 1), cfg.init_opacity, dtype=dtype, device=device)),
            "sh_dc": (colors - 0.5) / SH_C0,
            "sh_rest": torch.zeros(n, (sh_degree + 1) ** 2 - 1, 3, dtype=dtype, device=device),
        }
        return params, {}

    def weights(self, x: Tensor) -> Tensor:
        """Skinning weights of canonical points, over the joints then any latent bones. [N, J(+K)]

        The last result is reused for the same tensor while neither it nor the source's
        parameters were updated in place (their versions) and in the same grad mode: HUGS's
        weight loss then reuses the forward's triplane decode.
        """
        return self._last_weights.get((x, *self.weight_source.parameters()), lambda: self._weights(x))

    def _weights(self, x: Tensor) -> Tensor:
        """The weight source at ``x``, uncached. [N, J(+K)]"""
        return self.weight_source(x)

    def transforms(self, posed) -> Tensor:
        """Canonical → posed transforms of every joint (and latent bone) of a frame. [J(+K), 4, 4]"""
        A = posed.joint_transforms[0]
        if self.refiner is not None:
            A = self.refiner(A)
        T = A @ self.canon_inverse.to(A.dtype)
        if self.latent is not None:
            T = torch.cat([T, self.latent(posed.joint_transforms[0]) @ self.canon_inverse[0].to(A.dtype)], 0)
        return T

    def skin(self, gaussians: GaussianSet, posed) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Blended transforms applied to the canonical Gaussians.

        Returns:
            means [N, 3], posed frames R·R(q) [N, 3, 3], activated scales [N, 3], opacities [N].
        """
        x = gaussians["means"]
        R, t = self.blend(x, posed)
        frames = R @ quat_to_rotmat(F.normalize(gaussians["quats"], dim=-1))
        return (R @ x[..., None])[..., 0] + t, frames, gaussians["scales"].exp(), gaussians["opacities"].squeeze(-1)

    def blend(self, x: Tensor, posed) -> tuple[Tensor, Tensor]:
        """The blended transform x ↦ R·x + t of each canonical point, weights read at ``x``.

        Returns:
            R [N, 3, 3], t [N, 3].
        """
        T = self.transforms(posed)  # [J, 4, 4]
        W = self.weights(x).to(T.dtype)  # [N, J]
        M = (W @ T[:, :3, :].reshape(T.shape[0], 12)).view(-1, 3, 4)  # [N, 3, 4]
        R, t = M[..., :3], M[..., 3]
        if not self.weight_source.normalised:
            # GART's weights need not sum to one, and it adds the global translation once after
            # blending; the body's transforms carry it, so Σw·transl is replaced by transl.
            transl = posed.joints[0, 0] - self.rest_root.to(t.dtype)  # the root turns about itself
            t = t - (W.sum(-1, keepdim=True) - 1) * transl
        return R, t

    def output(self, means: Tensor, frames: Tensor, scales: Tensor, opacities: Tensor, sh: Tensor) -> Gaussians:
        """Activated world-space Gaussians in the configured shape form.

        Args:
            means: [N, 3]; frames: posed rotations [N, 3, 3]; scales: [N, 3]; opacities: [N];
            sh: [N, K, 3].
        """
        common = dict(means=means, opacities=opacities, sh=sh, sh_frames=frames if self.cfg.sh_in_frame else None)
        if self.cfg.shape_output == "covariance":
            covars = frames @ torch.diag_embed(scales**2) @ frames.transpose(1, 2)
            return CovarianceGaussians(covars=covars, **common)
        return QuatScaleGaussians(quats=F.normalize(rotmat_to_quat(frames), dim=-1), scales=scales, **common)

    def forward(self, gaussians: GaussianSet, posed: BodyModelOutput) -> Gaussians:
        means, frames, scales, logits = self.skin(gaussians, posed)
        return self.output(means, frames, scales, torch.sigmoid(logits), stored_sh(gaussians))

    def canonical(self, gaussians: GaussianSet) -> QuatScaleGaussians:
        """The canonical Gaussians, activated: what a skin binds (export). [N, ·]"""
        quats = F.normalize(gaussians["quats"], dim=-1)
        return QuatScaleGaussians(means=gaussians["means"], quats=quats, scales=gaussians["scales"].exp(),
                                  opacities=torch.sigmoid(gaussians["opacities"])[:, 0], sh=stored_sh(gaussians),
                                  sh_frames=quat_to_rotmat(quats) if self.cfg.sh_in_frame else None)  # fmt: skip

    # -- losses ----------------------------------------------------------------------------

    def regularisers(self, gaussians: GaussianSet, posed: BodyModelOutput, visible: Tensor) -> dict[str, Tensor]:
        cfg = self.cfg
        terms = self.weight_source.regularisers()
        if cfg.lbs_loss:
            x = gaussians["means"]
            target = sw.topk_weights(self.tree, self.body.lbs_weights.float(), x, cfg.lbs_knn)
            terms["lbs"] = cfg.lbs_loss * F.mse_loss(self.weights(x)[:, : target.shape[1]], target)
        terms |= self._knn_std(gaussians)
        if cfg.small_scale:
            terms["small_scale"] = cfg.small_scale * gaussians["scales"].exp().max(-1).values.pow(2).mean()
        return terms

    def _knn_std(self, gaussians: GaussianSet) -> dict[str, Tensor]:
        """GART's smoothness terms: the std over each Gaussian's k nearest (itself included) of
        each attribute, averaged over Gaussians and channels, one weighted term per attribute."""
        cfg = self.cfg
        attrs = {"knn_std_q": (cfg.knn_std_q, lambda: gaussians["quats"]),
                 "knn_std_s": (cfg.knn_std_s, lambda: gaussians["scales"].exp()),
                 "knn_std_o": (cfg.knn_std_o, lambda: torch.sigmoid(gaussians["opacities"])),
                 "knn_std_color": (cfg.knn_std_color, lambda: gaussians["sh_dc"].flatten(1)),
                 "knn_std_sh": (cfg.knn_std_sh, lambda: gaussians["sh_rest"].flatten(1))}  # fmt: skip
        attrs = {name: (w, get) for name, (w, get) in attrs.items() if w}
        if not attrs:
            return {}
        x = gaussians["means"].detach().cpu().double().numpy()
        k = min(cfg.knn_std_k, len(x))
        if k < 2:  # a std needs two samples
            return {}
        _, idx = cKDTree(x).query(x, k=k, workers=torch.get_num_threads())  # each query as on one thread
        idx = torch.as_tensor(np.asarray(idx).reshape(len(x), k), device=gaussians["means"].device)
        # One gather for all attributes: no higher SH at degree 0 means no term, as GART sets it to zero.
        values = {name: get() for name, (_, get) in attrs.items()}
        values = {name: v for name, v in values.items() if v.shape[1]}  # [N, C] each
        if not values:
            return {}
        std = neighbour_std(torch.cat(list(values.values()), 1), idx)  # [N, ΣC]
        parts = std.split([v.shape[1] for v in values.values()], 1)
        return {name: attrs[name][0] * part.mean() for name, part in zip(values, parts)}


@DEFORMERS.register("pose_residual")
class PoseResidual(LBS):
    """LBS plus a pose-conditioned MLP of per-Gaussian residuals (position, rotation, scale,
    opacity), zero at initialisation."""

    learning_rates = {**LBS.learning_rates, "residual": 1e-4}

    @dataclass(frozen=True)
    class Config(LBS.Config):
        residual_freqs: int = 6
        residual_width: int = 128

    def prepare(self, shape: dict[str, Tensor]) -> None:
        super().prepare(shape)
        self.residual = GaussianResidual(self.body.num_joints, self.cfg.residual_freqs, self.cfg.residual_width)

    def forward(self, gaussians: GaussianSet, posed: BodyModelOutput) -> Gaussians:
        means, frames, scales, logits = self.skin(gaussians, posed)
        code = pose_features(posed.joint_transforms[0], self.body.parents).to(means.dtype)
        d_mean, d_rot, d_scale, d_opacity = self.residual(gaussians["means"], code)
        return self.output(means + d_mean, frames @ d_rot, scales * d_scale.exp(), torch.sigmoid(logits + d_opacity),
                           stored_sh(gaussians))


def stored_sh(gaussians: GaussianSet) -> Tensor:
    """The set's SH coefficients, DC first. [N, K, 3]"""
    return torch.cat([gaussians["sh_dc"], gaussians["sh_rest"]], dim=1)


def first_edge_pair_distance(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """HUGS's initial size of each vertex (``hugs_trimlp.py::initialize``): of the mesh's unique
    edges in trimesh's order (each sorted, then lexicographic), the first two incident to the
    vertex, e0 and e1; the larger of |v[e0[0]] − v[e1[0]]| and |v[e0[1]] − v[e1[1]]| (HUGS indexes
    ``edges[selected][0]`` and ``[1]``: two edges, not one edge's two ends).

    Args:
        v: vertices. [V, 3]
        f: triangles. [F, 3]

    Returns:
        The distance per vertex. [V]
    """
    edges = np.unique(np.sort(f[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1), axis=0)  # [E, 2] lexicographic
    ends = edges.reshape(-1)  # edge i's ends at 2i and 2i + 1
    order = np.argsort(ends, kind="stable")  # by vertex, then by edge index
    count = np.bincount(ends, minlength=len(v))
    first = np.minimum(np.searchsorted(ends[order], np.arange(len(v))), len(ends) - 2)
    e0, e1 = edges[order[first] // 2], edges[order[first + 1] // 2]  # [V, 2] each
    out = np.linalg.norm(v[e0] - v[e1], axis=-1).max(1)
    # Meshes other than HUGS's closed SMPL (a learned cage) may leave a vertex on fewer than
    # two edges, where HUGS's indexing has no second edge: its one edge's length, else the median.
    single = count == 1
    out[single] = np.linalg.norm(np.diff(v[edges[order[first[single]] // 2]], axis=1)[:, 0], axis=-1)
    out[count == 0] = np.median(out[count > 0])
    return out
