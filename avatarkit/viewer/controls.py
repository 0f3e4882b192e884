"""Which joints and expression coefficients the viewer's sliders drive, and how they pose.

A slider's rotation (axis-angle, degrees) is composed after the frame's own rotation of
that joint, in the joint's local frame; expression sliders add to the frame's
coefficients. Body models are told apart by the arguments they declare (``parameters_spec``):
``body_pose`` (SMPL, Anny: every joint after the root in one argument) or one
``<joint>_pose`` argument a joint (FLAME).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from avatarkit.body_models import BodyModel
from avatarkit.rotations import axis_angle_to_rotmat

#: Name parts of the joints that get sliders on bodies with a ``body_pose`` argument.
MAIN_JOINTS = ("spine2", "neck", "head", "shoulder", "elbow", "hip", "knee")
#: At most this many joints get sliders.
MAX_JOINTS = 12


@dataclass(frozen=True)
class JointControl:
    """One joint the viewer can rotate.

    Attributes:
        label: the joint's name.
        arg: the body-model argument that holds its rotation.
        index: the joint's place within ``arg``.
        count: how many joints ``arg`` holds.
    """

    label: str
    arg: str
    index: int
    count: int


def joint_controls(body: BodyModel) -> list[JointControl]:
    """The main joints of a body model, by the layout of its pose arguments."""
    args = body.parameter_names()
    names = list(body.joint_names)
    if "body_pose" in args and len(names) > 1:
        rest = names[1:]
        chosen = [i for i, n in enumerate(rest) if any(key in n.lower() for key in MAIN_JOINTS)][:MAX_JOINTS]
        return [JointControl(rest[i], "body_pose", i, len(rest)) for i in chosen]
    return [JointControl(a[: -len("_pose")], a, 0, 1) for a in args if a.endswith("_pose")][:MAX_JOINTS]


def expression_count(body: BodyModel) -> int:
    """How many expression coefficients the body model takes (0 without an ``expression`` argument)."""
    return body.parameter_size("expression")


def apply_controls(
    args: dict[str, Tensor],
    controls: list[JointControl],
    rotations: dict[str, tuple[float, float, float]],
    expression: list[float],
    n_expression: int = 0,
) -> dict[str, Tensor]:
    """Body arguments with the sliders' rotations and expression offsets applied.

    Args:
        args: the frame's batch-1 body arguments (axis-angle poses). {name: [1, D]}
        controls: the joints the rotations address.
        rotations: axis-angle in degrees by joint label; absent or zero leaves a joint alone.
        expression: offsets of the first coefficients of ``expression``.
        n_expression: the body model's expression count (for frames without the argument).

    Returns:
        New arguments; a touched pose argument becomes rotation matrices [1, n, 3, 3].
    """
    out = dict(args)
    device = next((v.device for v in args.values() if torch.is_tensor(v)), None)  # the frame's
    for arg in sorted({c.arg for c in controls}):
        mine = [c for c in controls if c.arg == arg and any(rotations.get(c.label, (0.0, 0.0, 0.0)))]
        if not mine:
            continue
        count = mine[0].count
        base = args.get(arg)
        aa = torch.zeros(1, count, 3, device=device) if base is None else base.reshape(1, count, 3).float()
        R = axis_angle_to_rotmat(aa)  # [1, n, 3, 3]
        for c in mine:
            delta = torch.deg2rad(torch.tensor(rotations[c.label], dtype=torch.float32, device=R.device))
            R[:, c.index] = R[:, c.index] @ axis_angle_to_rotmat(delta)
        out[arg] = R
    if any(expression):
        base = args.get("expression")
        offsets = torch.tensor(expression, dtype=torch.float32, device=device)[None]  # [1, E']
        coeffs = torch.zeros(1, max(n_expression, offsets.shape[1]), device=device) if base is None else base.clone().float()
        coeffs[:, : offsets.shape[1]] += offsets
        out["expression"] = coeffs
    return out
