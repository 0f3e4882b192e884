"""Pose-conditioned networks on top of linear blend skinning.

All read the frame's pose from the body model's skinning transforms (rest → posed), so
they work with every body model: a joint's local rotation is the rotation part of
A_parent⁻¹·A_j. Each starts as (or within 1e-3 of) the identity.

* :class:`PoseRefiner` (GauHuman): per-joint rotation corrections, right-multiplied onto
  each non-root joint's local rotation before the kinematic chain is re-evaluated.
* :class:`LatentBones` (GART): K extra bone transforms predicted from the pose, composed
  after the root's transform; their skinning weights are extra channels of the weight source.
* :class:`GaussianResidual`: per-Gaussian residuals of position, rotation, log-scale and
  opacity logit from the pose and the canonical position.
* :class:`FloaterRotation`: the seed essay's floaters, a per-Gaussian extra rotation from
  the pose and the Gaussian's own local coordinates.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from avatarkit.body_models.lbs import rodrigues
from avatarkit.deformers.skinning_weights import mlp, positional_encoding, zero_last
from avatarkit.rotations import quat_to_rotmat


def local_transforms(A: Tensor, parents: Tensor) -> Tensor:
    """Each joint's transform relative to its parent's: A_parent⁻¹·A_j (A_0 for the root). [J, 4, 4]"""
    rel = A.clone()
    rel[1:] = torch.linalg.inv(A[parents[1:]]) @ A[1:]
    return rel


def pose_features(A: Tensor, parents: Tensor) -> Tensor:
    """The non-root local rotations minus identity, flattened: a smooth pose code. [9(J-1)]"""
    R = local_transforms(A, parents)[1:, :3, :3]
    return (R - torch.eye(3, dtype=A.dtype, device=A.device)).reshape(-1)


class PoseRefiner(nn.Module):
    """GauHuman's pose correction: MLP(pose) → axis-angle per non-root joint.

    Args:
        parents: the body's kinematic tree. [J]
        rest_joints: joint positions at rest, where each local rotation pivots. [J, 3]
        width: hidden width (two layers).
    """

    def __init__(self, parents: Tensor, rest_joints: Tensor, width: int = 128):
        super().__init__()
        J = parents.shape[0]
        self.register_buffer("parents", parents.clone(), persistent=False)
        self.register_buffer("rest_joints", rest_joints.detach().float(), persistent=False)
        self.net = zero_last(mlp([9 * (J - 1), width, width, 3 * (J - 1)]))

    def forward(self, A: Tensor) -> Tensor:
        """Corrected skinning transforms. A: [J, 4, 4] → [J, 4, 4]"""
        J = A.shape[0]
        delta = rodrigues(self.net(pose_features(A, self.parents)).view(J - 1, 3))  # [J-1, 3, 3]
        p = self.rest_joints.to(A.dtype)
        pivot = torch.eye(4, dtype=A.dtype, device=A.device).repeat(J - 1, 1, 1)
        pivot[:, :3, :3] = delta
        pivot[:, :3, 3] = p[1:] - (delta @ p[1:, :, None])[..., 0]  # rotation about the joint
        rel = local_transforms(A, self.parents)
        out = [A[0]]
        for j in range(1, J):  # parents come first in SMPL/FLAME/Anny orderings
            out.append(out[int(self.parents[j])] @ rel[j] @ pivot[j - 1])
        return torch.stack(out)


class LatentBones(nn.Module):
    """GART's latent bones: MLP(pose) → K rigid transforms applied after the root's.

    Args:
        parents: the body's kinematic tree. [J]
        count: K, the number of latent bones.
        width, depth: the MLP (LeakyReLU).
    """

    def __init__(self, parents: Tensor, count: int, width: int = 256, depth: int = 4):
        super().__init__()
        J = parents.shape[0]
        self.count = count
        self.register_buffer("parents", parents.clone(), persistent=False)
        self.net = mlp([9 * (J - 1)] + [width] * depth + [7 * count], nn.LeakyReLU)
        last = [m for m in self.net if isinstance(m, nn.Linear)][-1]
        nn.init.normal_(last.weight, std=1e-3)
        nn.init.zeros_(last.bias)

    def forward(self, A: Tensor) -> Tensor:
        """Latent bone transforms in posed space. A: [J, 4, 4] → [K, 4, 4]"""
        out = self.net(pose_features(A, self.parents)).view(self.count, 7)
        q = out[:, :4] + torch.tensor([1.0, 0, 0, 0], dtype=out.dtype, device=out.device)
        M = torch.eye(4, dtype=A.dtype, device=A.device).repeat(self.count, 1, 1)
        M[:, :3, :3] = quat_to_rotmat(torch.nn.functional.normalize(q, dim=-1)).to(A.dtype)
        M[:, :3, 3] = out[:, 4:].to(A.dtype)
        return A[0] @ M


class GaussianResidual(nn.Module):
    """Per-Gaussian pose-dependent residuals, exactly zero at initialisation.

    The pose enters through one linear map shared by all Gaussians, added to a per-Gaussian
    encoding of the canonical position, so the cost per Gaussian is independent of J.

    Args:
        joints: J of the body model.
        freqs: positional-encoding frequencies of the canonical position.
        width: hidden width.
    """

    def __init__(self, joints: int, freqs: int = 6, width: int = 128):
        super().__init__()
        self.freqs = freqs
        self.pose_in = nn.Linear(9 * (joints - 1), width)
        self.point_in = nn.Linear(3 + 6 * freqs, width, bias=False)
        self.head = zero_last(mlp([width, width, 10]))

    def forward(self, x: Tensor, pose: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Residuals for canonical points x [N, 3] under pose code [9(J-1)].

        Returns:
            Δposition [N, 3] (world), Δrotation [N, 3, 3], Δlog-scale [N, 3], Δopacity logit [N].
        """
        h = torch.relu(self.pose_in(pose)[None] + self.point_in(positional_encoding(x.detach(), self.freqs)))
        out = self.head(h).to(x.dtype)  # [N, 10]
        return out[:, :3], rodrigues(out[:, 3:6]), out[:, 6:9], out[:, 9]


class FloaterRotation(nn.Module):
    """Per-Gaussian axis-angle from the pose code and local coordinates, zero at initialisation.

    Args:
        joints: J of the body model.
        width: hidden width.
    """

    def __init__(self, joints: int, width: int = 32):
        super().__init__()
        self.pose_in = nn.Linear(9 * (joints - 1), width)
        self.point_in = nn.Linear(3 + 6 * 4, width, bias=False)
        self.head = zero_last(mlp([width, width, 3]))

    def forward(self, local: Tensor, pose: Tensor) -> Tensor:
        """Rotations for local coordinates [N, 3] under pose code [9(J-1)]. → [N, 3, 3]"""
        h = torch.relu(self.pose_in(pose)[None] + self.point_in(positional_encoding(local.detach(), 4)))
        return rodrigues(self.head(h).to(local.dtype))
