"""A trained avatar as a skin: canonical Gaussians, the body's joints and four weights a splat.

This is what a glTF skin can hold of an avatar (:mod:`avatarkit.export.gltf` writes it):
the Gaussians in the deformer's canonical space, each joint's global transform in that
space (the bind pose), and per splat the four largest of the deformer's own skinning
weights, renormalised and rounded to 8 bits that sum to exactly 255 (so a reader that
stores weights in bytes, as Spark does, blends the same numbers). A frame of motion is
then every joint's global transform, and a splat moves by

    M = Σ_k w_k · G_k · B_k⁻¹,   μ = M·μ_c,   Σ = M·Σ_c·Mᵀ

with G the frame's and B the bind pose's joint transforms: glTF's linear blend skinning
applied to the covariance (:func:`skinned`). What each deformer contributes, and what a
skin cannot carry, is in docs/export.md ("glTF").

Per deformer (``BINDINGS``):

- ``lbs``, ``pose_residual`` and ``trimlp`` (GART, HUGS, GauHuman): the weight source's
  weights at the stored canonical positions, over the body's joints (GART's latent bones
  dropped), under the canonical Gaussians (HUGS's decoded ones); the bind pose is the
  deformer's canonical pose (Da, star, big or rest).
- ``triangle_binding`` (GaussianAvatars): the LBS weights of the bound triangle's vertices,
  blended at the Gaussian's point on the face (the centroid for the ``offset``
  parameterisation, its barycentric coordinates otherwise); the bind pose is the rest
  pose with the subject's shape and no expression.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from avatarkit.avatar.poses import canonical_pose
from avatarkit.avatar.source import AvatarSource, Pose
from avatarkit.body_models import BodyModelOutput
from avatarkit.deformers.lbs import canonical_body_pose
from avatarkit.errors import AvatarkitError
from avatarkit.export.bake import bake
from avatarkit.gaussians import CovarianceGaussians, QuatScaleGaussians
from avatarkit.rotations import quat_to_rotmat

#: Bones a splat may follow: glTF's JOINTS_0/WEIGHTS_0 and Spark's SplatSkinning hold four.
BONES = 4
#: Joints an 8-bit JOINTS_0 (and Spark's bone index) can name.
MAX_JOINTS = 256


@dataclass
class Skin:
    """Canonical splats with four joints and weights each, and the skeleton they follow.

    Attributes:
        gaussians: canonical Gaussians, baked (unit wxyz quaternions, linear scales,
            activated opacities, SH in world directions of the canonical space). [N, ·]
        sh_degree: SH degree of ``gaussians.sh``.
        joint_names: one name per joint. [J]
        parents: each joint's parent, -1 for the root. [J]
        bind: each joint's global transform in the canonical pose (rotation, joint
            position). [J, 4, 4] float64
        rest_joints: each joint's rest position with the subject's shape, from which
            :func:`joint_globals` places the joints of every frame. [J, 3] float64
        joints: the four joints each splat follows. [N, 4] uint8
        weights: their weights in 1/255, summing to 255. [N, 4] uint8
        deformer: the deformer's registered name.
        notes: what the skin leaves out, in words, for the command to print.
    """

    gaussians: QuatScaleGaussians
    sh_degree: int
    joint_names: list[str]
    parents: np.ndarray
    bind: np.ndarray
    rest_joints: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    deformer: str
    notes: list[str] = field(default_factory=list)

    @property
    def float_weights(self) -> np.ndarray:
        """The weights as the file's normalised bytes decode them. [N, 4] float64"""
        return self.weights.astype(np.float64) / 255.0


def joint_globals(out: BodyModelOutput, rest_joints: np.ndarray) -> np.ndarray:
    """Every joint's global transform of a body-model output (batch 1). [J, 4, 4] float64

    ``joint_transforms`` A_j = G_j·T(−j_j) take a point of the rest-shaped body to its posed
    place, with j_j joint j's rest position; G_j = A_j·T(j_j) keeps A_j's rotation and puts
    the joint where A_j moves its rest position. Taking j from the subject's rest pose for
    every frame keeps G_j·B_j⁻¹ = A_j·A_bind,j⁻¹ exact, also where a frame's own rest joints
    differ (FLAME's expressions move them).

    Args:
        out: the body model's output.
        rest_joints: each joint's rest position with the subject's shape. [J, 3]
    """
    A = out.joint_transforms[0].detach().cpu().double().numpy()  # [J, 4, 4]
    G = A.copy()
    G[:, :3, 3] = np.einsum("jab,jb->ja", A[:, :3, :3], rest_joints) + A[:, :3, 3]
    return G


def top_weights(W: np.ndarray, bones: int = BONES) -> tuple[np.ndarray, np.ndarray]:
    """The ``bones`` largest weights of each row, renormalised and rounded to bytes that sum to 255.

    Rounding is by largest remainder, so the stored weights are the nearest 8-bit ones with
    the exact sum; rows whose weights are all ≤ 0 are given to their largest entry.

    Args:
        W: skinning weights over the joints. [N, J]
        bones: joints kept per row.

    Returns:
        Joint indices [N, bones] uint8 (largest weight first) and weights [N, bones] uint8.
    """
    W = np.clip(np.asarray(W, np.float64), 0, None)
    if W.shape[1] < bones:
        W = np.pad(W, ((0, 0), (0, bones - W.shape[1])))
    idx = np.argsort(-W, axis=1, kind="stable")[:, :bones]  # [N, bones]
    top = np.take_along_axis(W, idx, 1)
    total = top.sum(1, keepdims=True)
    top = np.where(total > 0, top / np.maximum(total, 1e-300), np.eye(1, bones))  # [N, bones]
    scaled = top * 255.0
    q = np.floor(scaled).astype(np.int64)
    short = 255 - q.sum(1)  # [N] in 0..bones-1
    order = np.argsort(-(scaled - q), axis=1, kind="stable")
    ranks = np.argsort(order, axis=1)
    q += ranks < short[:, None]
    idx = np.where(q > 0, idx, 0)  # an unused slot names joint 0 with weight 0
    return idx.astype(np.uint8), q.astype(np.uint8)


def skin_matrices(globals_: np.ndarray, bind: np.ndarray) -> np.ndarray:
    """glTF's joint matrices G_j·B_j⁻¹. [J, 4, 4]"""
    return globals_ @ np.linalg.inv(bind)


def skinned(skin: Skin, globals_: np.ndarray) -> CovarianceGaussians:
    """The skin posed by joint transforms: glTF linear blend skinning of centres and covariances.

    This is what a skin-aware reader renders (Spark's linear-blend mode does exactly this),
    with the 8-bit weights of the file. SH stay as stored, evaluated along the direction
    from the camera to the posed centre.

    Args:
        skin: the skin.
        globals_: each joint's global transform of the frame. [J, 4, 4]

    Returns:
        Posed Gaussians, float32, on the CPU. [N, ·]
    """
    g = skin.gaussians
    S = torch.as_tensor(skin_matrices(globals_, skin.bind), device="cpu")  # [J, 4, 4]; cpu: export arrays
    w = torch.as_tensor(skin.float_weights, device="cpu")  # [N, 4]; cpu: export arrays
    j = torch.as_tensor(skin.joints.astype(np.int64), device="cpu")  # [N, 4]; cpu: export arrays
    M = (w[..., None, None] * S[j][..., :3, :]).sum(1)  # [N, 3, 4]
    x = g.means.double()
    means = (M[..., :3] @ x[..., None])[..., 0] + M[..., 3]  # [N, 3]
    RS = quat_to_rotmat(g.quats.double()) * g.scales.double()[:, None, :]  # [N, 3, 3]
    A = M[..., :3] @ RS
    return CovarianceGaussians(means=means.float(), covars=(A @ A.transpose(1, 2)).float(),
                               opacities=g.opacities.float(), sh=g.sh.float())  # fmt: skip


# -- per deformer ----------------------------------------------------------------------------


@dataclass
class Binding:
    """What a deformer gives the skin: canonical Gaussians, weights over the joints and the bind pose."""

    gaussians: QuatScaleGaussians  # canonical, activated; sh_frames where the SH live in frames
    weights: np.ndarray  # [N, J]
    bind_pose: Pose
    notes: list[str]


def lbs_binding(source: AvatarSource) -> Binding:
    """GART, HUGS, GauHuman: the weight source at the canonical means, in the canonical pose."""
    avatar, d = source.avatar, source.avatar.deformer
    g, J = avatar.gaussians, avatar.body.num_joints
    with torch.no_grad():
        W = d.weights(g["means"])  # [N, J(+K)]
        gs = d.canonical(g)
    notes = []
    if W.shape[1] > J:
        notes.append(f"{W.shape[1] - J} latent bones (pose-driven, GART) are not in the skin; their weight is "
                     "given to the body's joints")  # fmt: skip
    if getattr(d, "refiner", None) is not None:
        notes.append("the pose refiner's joint corrections (GauHuman) are not in the skin")
    if hasattr(d, "residual"):
        notes.append("the pose-conditioned per-Gaussian residuals are not in the skin")
    base = canonical_pose(source)
    body_pose = canonical_body_pose(d.cfg.canonical_pose, J, avatar.device)
    args = dict(base.args) if body_pose is None else {**base.args, "body_pose": body_pose.cpu()}
    return Binding(gs, W[:, :J].detach().cpu().double().numpy(), Pose(f"canonical_{d.cfg.canonical_pose}", args), notes)


def triangle_binding(source: AvatarSource) -> Binding:
    """GaussianAvatars: the bound triangle's vertex weights at the Gaussian's point on the face."""
    avatar, d = source.avatar, source.avatar.deformer
    pose = canonical_pose(source)
    _, gs = source.posed(pose)
    g = avatar.gaussians
    faces = avatar.body.faces[g["binding"]]  # [N, 3]
    if d.cfg.parameterisation == "barycentric":
        uv = g["means"][:, :2].detach().clamp(0, 1)
        bary = torch.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], -1).clamp_min(0)  # [N, 3]
    else:
        bary = torch.full(faces.shape, 1 / 3, dtype=avatar.body.lbs_weights.dtype, device=faces.device)
    W = torch.einsum("nk,nkj->nj", bary.to(avatar.body.lbs_weights.dtype), avatar.body.lbs_weights[faces])  # [N, J]
    notes = ["expression blendshapes, pose correctives and the faces' stretch (FLAME, GaussianAvatars) are not "
             "in the skin: the head moves by its neck, jaw and eye joints only"]  # fmt: skip
    if getattr(d, "floaters", None) is not None:
        notes.append("the floaters' pose-conditioned rotations are not in the skin")
    return Binding(gs, W.detach().cpu().double().numpy(), pose, notes)


#: The deformers a skin can stand for, by registered name.
BINDINGS: dict[str, Callable[[AvatarSource], Binding]] = {
    "lbs": lbs_binding,
    "pose_residual": lbs_binding,
    "trimlp": lbs_binding,
    "triangle_binding": triangle_binding,
}


def build_skin(source: AvatarSource) -> Skin:
    """The skin of a trained avatar (see the module docstring for what each deformer gives)."""
    name = source.cfg["deformer"]["name"]
    if name not in BINDINGS:
        raise AvatarkitError(f"format=gltf skins the deformers {sorted(BINDINGS)}; this avatar's deformer is "
                             f"'{name}', which moves Gaussians by no joints a glTF skin can hold")  # fmt: skip
    body = source.avatar.body
    if body.num_joints > MAX_JOINTS:
        raise AvatarkitError(f"format=gltf: the body has {body.num_joints} joints; an 8-bit skin names {MAX_JOINTS}")
    binding = BINDINGS[name](source)
    baked = bake(binding.gaussians, source.sh_degree)
    rest_joints = body_output(source, canonical_pose(source)).joints[0, : body.num_joints].detach().cpu().double().numpy()
    bind = joint_globals(body_output(source, binding.bind_pose), rest_joints)
    idx, w = top_weights(binding.weights)
    parents = body.parents.detach().cpu().numpy().astype(np.int64)
    return Skin(baked.gaussians, baked.sh_degree, list(body.joint_names), parents, bind, rest_joints, idx, w,
                name, binding.notes + baked.notes)  # fmt: skip


def body_output(source: AvatarSource, pose: Pose) -> BodyModelOutput:
    """The body model's output for ``pose``."""
    with torch.no_grad():
        return source.avatar.body(**{k: v.to(source.avatar.device) for k, v in pose.args.items()})


def motion(source: AvatarSource, skin: Skin, poses: list[Pose]) -> np.ndarray:
    """Every joint's global transform in every frame of ``poses``. [T, J, 4, 4] float64"""
    J = len(skin.joint_names)
    return np.stack([joint_globals(body_output(source, p), skin.rest_joints) for p in poses]) if poses else np.zeros((0, J, 4, 4))


def check_rigid(globals_: np.ndarray, where: str) -> None:
    """Refuses joint transforms that are not rotations with translations (glTF nodes hold TRS)."""
    R = globals_[..., :3, :3]
    err = float(np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max()) if R.size else 0.0
    if err > 1e-4:
        raise AvatarkitError(f"{where}: joint transforms are not rotations (|RRᵀ − I| = {err:.3g}); "
                             "a glTF node cannot hold them")  # fmt: skip
