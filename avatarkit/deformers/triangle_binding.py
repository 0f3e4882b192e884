"""GaussianAvatars' binding: every Gaussian lives in the local frame of a parent triangle."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from avatarkit import memory
from avatarkit.body_models.base import BodyModel, BodyModelOutput
from avatarkit.deformers.base import DEFORMERS, Deformer
from avatarkit.deformers.pose_networks import FloaterRotation, pose_features
from avatarkit.errors import AvatarkitError
from avatarkit.gaussians import Gaussians, GaussianSet, QuatScaleGaussians, inverse_sigmoid
from avatarkit.rotations import quat_multiply, rotmat_to_quat


def face_frames(verts: Tensor, faces: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Centroid, orthonormal frame and scale of every triangle, as GaussianAvatars builds them.

    The frame's first axis runs along edge v0→v1, the second is the normal, the third
    completes it in the plane; the scale k is the mean of edge |v1-v0| and the height
    of v2 over that edge.

    Args:
        verts: mesh vertices. [..., V, 3]
        faces: vertex indices. [F, 3]

    Returns:
        centroids [..., F, 3], rotations (columns = axes) [..., F, 3, 3], scales k [..., F, 1].
    """
    v0, v1, v2 = verts[..., faces[:, 0], :], verts[..., faces[:, 1], :], verts[..., faces[:, 2], :]
    e1, e2 = v1 - v0, v2 - v0  # [..., F, 3]
    a0 = torch.nn.functional.normalize(e1, dim=-1)
    a1 = torch.nn.functional.normalize(torch.cross(a0, e2, dim=-1), dim=-1)
    a2 = -torch.nn.functional.normalize(torch.cross(a1, a0, dim=-1), dim=-1)
    R = torch.stack([a0, a1, a2], dim=-1)  # [..., F, 3, 3]
    k = 0.5 * (e1.norm(dim=-1, keepdim=True) + (a2 * e2).sum(-1, keepdim=True).abs())  # [..., F, 1]
    return (v0 + v1 + v2) / 3, R, k


@DEFORMERS.register("triangle_binding")
class TriangleBinding(Deformer):
    """μ_w = k·R·μ + T, r_w = q(R) ⊗ r, s_w = k·exp(s), with μ, r, s local to face ``binding``.

    Two parameterisations of the stored mean: ``offset`` (the official code's free offset
    from the centroid in units of k) and ``barycentric`` ((u, v, h): the point
    v0 + u·(v1−v0) + v·(v2−v0) on the face, lifted h·k along its normal, as SplattingAvatar
    places Gaussians). With ``floater_threshold`` > 0, Gaussians whose height |h| above
    their face exceeds it (lashes, brows, hair standing off the surface) are floaters:
    they stay anchored to the face point below them but turn about it by an extra rotation
    from a small pose-conditioned MLP, zero at initialisation.
    """

    @dataclass(frozen=True)
    class Config:
        gaussians_per_face: int = 1
        init_opacity: float = 0.1
        init_scale: float = 1.0  # in units of the face scale k
        parameterisation: str = "offset"  # offset | barycentric
        floater_threshold: float = 0.0  # |h| in units of k; 0: no floaters
        floater_width: int = 32

    learning_rates = {"floaters": 1e-4}

    def __init__(self, cfg: "TriangleBinding.Config", body: BodyModel):
        super().__init__(cfg, body)
        if cfg.parameterisation not in ("offset", "barycentric"):
            raise AvatarkitError(f"deformer.parameterisation must be 'offset' or 'barycentric', got {cfg.parameterisation!r}")
        self.floaters = FloaterRotation(body.num_joints, cfg.floater_width) if cfg.floater_threshold > 0 else None

    def initial(self, rest: BodyModelOutput, sh_degree: int) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        F = self.body.faces.shape[0]
        n = F * self.cfg.gaussians_per_face
        if self.cfg.gaussians_per_face < 1:
            raise AvatarkitError(f"deformer.gaussians_per_face must be ≥ 1, got {self.cfg.gaussians_per_face}")
        memory.require(memory.gaussian_state_bytes(n, sh_degree), f"{n} Gaussians ({F} faces)", "deformer.gaussians_per_face")
        g = torch.Generator().manual_seed(0)
        dtype, device = rest.vertices.dtype, rest.vertices.device
        start = [1 / 3, 1 / 3, 0.0] if self.cfg.parameterisation == "barycentric" else [0.0, 0.0, 0.0]  # centroid
        params = {
            "means": torch.tensor(start, dtype=dtype, device=device).repeat(n, 1),
            "quats": torch.tensor([1.0, 0, 0, 0], dtype=dtype, device=device).repeat(n, 1),
            "scales": torch.full((n, 3), math.log(self.cfg.init_scale), dtype=dtype, device=device),
            "opacities": inverse_sigmoid(torch.full((n, 1), self.cfg.init_opacity, dtype=dtype, device=device)),
            # The official code stores U(0, 1)/255 as the SH DC coefficient (not as a colour):
            # colours start at 0.5 + SH_C0·U(0, 1/255), a grey within 0.0012 of 0.5.
            "sh_dc": torch.rand(n, 1, 3, generator=g, dtype=dtype).to(device) / 255,  # cpu: drawn with the CPU generator, as on every device
            "sh_rest": torch.zeros(n, (sh_degree + 1) ** 2 - 1, 3, dtype=dtype, device=device),
        }
        binding = torch.arange(F, device=self.body.faces.device).repeat_interleave(self.cfg.gaussians_per_face)  # [N]
        return params, {"binding": binding}

    def anchors(self, gaussians: GaussianSet) -> Tensor:
        return self.body.faces[gaussians["binding"], 0]

    def forward(self, gaussians: GaussianSet, posed: BodyModelOutput) -> Gaussians:
        verts, faces = posed.vertices[0], self.body.faces
        T, R, k = face_frames(verts, faces)  # [F, 3], [F, 3, 3], [F, 1]
        b = gaussians["binding"]
        Rb, kb = R[b], k[b]  # [N, 3, 3], [N, 1]
        local = gaussians["means"]  # [N, 3]
        normal = Rb[..., 1]  # the frame's second axis [N, 3]
        if self.cfg.parameterisation == "barycentric":
            v0, v1, v2 = (verts[faces[b, i]] for i in range(3))
            height = local[:, 2:]  # [N, 1]
            means = v0 + local[:, :1] * (v1 - v0) + local[:, 1:2] * (v2 - v0) + kb * height * normal
        else:
            height = local[:, 1:2]
            means = kb * (Rb @ local[..., None]).squeeze(-1) + T[b]  # [N, 3]
        quats = quat_multiply(rotmat_to_quat(Rb), gaussians["quats"])  # [N, 4]
        if self.floaters is not None:
            code = pose_features(posed.joint_transforms[0], self.body.parents).to(local.dtype)
            floating = (height.detach().abs() > self.cfg.floater_threshold).squeeze(-1)  # [N]
            turn = self.floaters(local, code)  # [N, 3, 3]
            anchor = means - kb * height * normal  # the face point below each Gaussian
            turned = anchor + (turn @ (means - anchor)[..., None])[..., 0]
            means = torch.where(floating[:, None], turned, means)
            quats = torch.where(floating[:, None], quat_multiply(rotmat_to_quat(turn), quats), quats)
        return QuatScaleGaussians(
            means=means,
            quats=quats,
            scales=kb * gaussians["scales"].exp(),  # [N, 3]
            opacities=torch.sigmoid(gaussians["opacities"]).squeeze(-1),  # [N]
            sh=torch.cat([gaussians["sh_dc"], gaussians["sh_rest"]], dim=1),  # [N, K, 3]
        )
