"""Linear blend skinning: Rodrigues, the kinematic chain and vertex blending.

The kinematic chain is evaluated one tree level at a time (all joints of equal depth in
one batched matmul) instead of one joint at a time, and the skinning blends only the
3×4 part of each transform: both are where a per-call SMPL/FLAME forward spends its time.
"""

from __future__ import annotations

import torch
from torch import Tensor

#: Offset added to every rotation vector before its norm, as smplx's ``batch_rodrigues``
#: does. It shifts the angle by ~1e-8 rad, i.e. vertices by ~1e-9 m, so reproducing it
#: is what lets a model file give smplx's vertices to 1e-10 in float64. It also keeps the
#: division below finite at the zero rotation.
RODRIGUES_EPS = 1e-8


def rodrigues(rot_vecs: Tensor) -> Tensor:
    """Rotation matrices of axis-angle vectors, numerically identical to smplx.

    Args:
        rot_vecs: axis × angle in radians. [..., 3]

    Returns:
        Rotation matrices. [..., 3, 3]
    """
    angle = torch.norm(rot_vecs + RODRIGUES_EPS, dim=-1, keepdim=True)  # [..., 1]
    axis = rot_vecs / angle  # [..., 3]
    cos = torch.cos(angle)[..., None]  # [..., 1, 1]
    sin = torch.sin(angle)[..., None]  # [..., 1, 1]
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).unflatten(-1, (3, 3))  # [..., 3, 3]
    eye = torch.eye(3, dtype=rot_vecs.dtype, device=rot_vecs.device)
    return eye + sin * K + (1 - cos) * (K @ K)


def tree_levels(parents: Tensor) -> list[tuple[Tensor, Tensor]]:
    """Groups joints by depth for a level-by-level kinematic chain.

    Args:
        parents: parent of each joint, -1 for the root; parents come before children. [J]

    Returns:
        Per depth, the joint ids and the position of each one's parent within the
        previous depth's ids. Depth 0 holds the root with an empty parent list.
    """
    parents_list = [int(p) for p in parents.tolist()]
    depth: list[int] = []
    for j, p in enumerate(parents_list):
        if p >= j:
            raise ValueError(f"joint {j} has parent {p}: parents must precede their children")
        depth.append(0 if p < 0 else depth[p] + 1)
    levels: list[tuple[Tensor, Tensor]] = []
    previous: list[int] = []
    for d in range(max(depth) + 1):
        ids = [j for j in range(len(depth)) if depth[j] == d]
        pos = [previous.index(parents_list[j]) for j in ids] if d else []
        levels.append((torch.tensor(ids, dtype=torch.long, device=parents.device),
                       torch.tensor(pos, dtype=torch.long, device=parents.device)))
        previous = ids
    return levels


def kinematic_chain(
    rot_mats: Tensor, joints: Tensor, parents: Tensor, levels: list[tuple[Tensor, Tensor]], order: Tensor
) -> tuple[Tensor, Tensor]:
    """Posed joints and relative skinning transforms of a kinematic tree.

    Args:
        rot_mats: local joint rotations. [B, J, 3, 3]
        joints: rest joint positions. [B, J, 3]
        parents: parent of each joint, -1 for the root. [J]
        levels: ``tree_levels(parents)``.
        order: permutation from the level-concatenated order back to joint order. [J]

    Returns:
        Posed joint positions [B, J, 3] and the transforms that map rest points to posed
        ones, ``[R | t - R j]`` in the last two dims. [B, J, 4, 4]
    """
    rel = joints - joints[:, parents.clamp_min(0)]  # offsets from the parents (the root's is unused) [B, J, 3]
    root_ids = levels[0][0]
    world_R = [rot_mats[:, root_ids]]  # per level: [B, n_level, 3, 3]
    world_t = [joints[:, root_ids]]  # per level: [B, n_level, 3]
    for ids, parent_pos in levels[1:]:
        R_parent = world_R[-1][:, parent_pos]  # [B, n, 3, 3]
        world_R.append(R_parent @ rot_mats[:, ids])
        world_t.append((R_parent @ rel[:, ids, :, None])[..., 0] + world_t[-1][:, parent_pos])
    R = torch.cat(world_R, 1)[:, order]  # [B, J, 3, 3]
    t = torch.cat(world_t, 1)[:, order]  # [B, J, 3]
    t_rel = t - (R @ joints[..., None])[..., 0]  # [B, J, 3]
    top = torch.cat([R, t_rel[..., None]], -1)  # [B, J, 3, 4]
    bottom = top.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(*top.shape[:2], 1, 4)  # [B, J, 1, 4]
    return t, torch.cat([top, bottom], -2)


def level_order(levels: list[tuple[Tensor, Tensor]]) -> Tensor:
    """The permutation that ``kinematic_chain`` uses to return joints in their own order.

    Args:
        levels: ``tree_levels(parents)``.

    Returns:
        For each joint, its index in the level-concatenated order. [J]
    """
    flat = torch.cat([ids for ids, _ in levels])
    return torch.argsort(flat)


def skin(points: Tensor, weights: Tensor, transforms: Tensor) -> Tensor:
    """Blends per-joint rigid transforms per point (linear blend skinning).

    Args:
        points: rest-pose points. [B, V, 3]
        weights: skinning weights, rows sum to 1. [V, J]
        transforms: joint transforms. [B, J, 4, 4]

    Returns:
        Skinned points. [B, V, 3]
    """
    B, J = transforms.shape[:2]
    T = (weights @ transforms[:, :, :3, :].reshape(B, J, 12)).unflatten(-1, (3, 4))  # [B, V, 3, 4]
    R, t = T.split([3, 1], -1)  # split, not two slices: its backward is one cat, no zero-filled buffers
    return (R @ points[..., None])[..., 0] + t[..., 0]
