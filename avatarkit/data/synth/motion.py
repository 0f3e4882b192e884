"""Smooth, deterministic pose and expression sequences for synthetic subjects.

Every channel is a sum of two sinusoids with seeded frequencies and phases over the
whole sequence, so the held-out last frames show new combinations of poses seen in
training rather than poses outside its range.
"""

from __future__ import annotations

import numpy as np

# SMPL joint indices (0 is the pelvis, driven by global_orient).
L_HIP, R_HIP, SPINE1, L_KNEE, R_KNEE, SPINE2, L_ANKLE, R_ANKLE = 1, 2, 3, 4, 5, 6, 7, 8
NECK, HEAD, L_SHOULDER, R_SHOULDER, L_ELBOW, R_ELBOW = 12, 15, 16, 17, 18, 19


def _wave(rng: np.random.Generator, t: np.ndarray, amplitude: float) -> np.ndarray:
    """A smooth signal in [-amplitude, amplitude] over ``t`` in [0, 1]. [T]"""
    f = rng.uniform(0.6, 1.8, 2)
    phase = rng.uniform(0, 2 * np.pi, 2)
    w = rng.uniform(0.3, 0.7)
    signal = w * np.sin(2 * np.pi * f[0] * t + phase[0]) + (1 - w) * np.sin(2 * np.pi * f[1] * t + phase[1])
    return amplitude * signal


def _times(n_frames: int) -> np.ndarray:
    return np.linspace(0.0, 1.0, n_frames) if n_frames > 1 else np.zeros(1)


def head_sequence(n_frames: int, num_betas: int, num_expression: int, seed: int) -> dict[str, np.ndarray]:
    """FLAME parameters of a talking, turning head.

    Args:
        n_frames: timesteps T.
        num_betas: shape coefficients S of the model.
        num_expression: expression coefficients E of the model.
        seed: makes the subject's shape and motion.

    Returns:
        smplx-named arrays: ``betas`` [T, S], ``expression`` [T, E], ``global_orient``,
        ``neck_pose``, ``jaw_pose``, ``leye_pose``, ``reye_pose``, ``transl`` [T, 3].
    """
    rng = np.random.default_rng(seed)
    t = _times(n_frames)
    T = len(t)
    betas = np.zeros(num_betas)
    betas[: min(10, num_betas)] = rng.normal(0.0, 0.8, min(10, num_betas))
    expression = np.zeros((T, num_expression))
    for k in range(min(10, num_expression)):
        expression[:, k] = _wave(rng, t, 1.6 / (1 + 0.3 * k))
    deg = np.pi / 180
    zero = np.zeros(T)
    global_orient = np.stack([_wave(rng, t, 8 * deg), _wave(rng, t, 10 * deg), zero], -1)
    neck_pose = np.stack([_wave(rng, t, 12 * deg), _wave(rng, t, 20 * deg), _wave(rng, t, 6 * deg)], -1)
    # The jaw only opens (positive x rotation), up to about 17 degrees.
    jaw_pose = np.stack([0.15 * (1 + _wave(rng, t, 1.0)), zero, zero], -1)
    gaze = np.stack([_wave(rng, t, 8 * deg), _wave(rng, t, 12 * deg), zero], -1)
    return {
        "betas": np.repeat(betas[None], T, 0),
        "expression": expression,
        "global_orient": global_orient,
        "neck_pose": neck_pose,
        "jaw_pose": jaw_pose,
        "leye_pose": gaze.copy(),
        "reye_pose": gaze.copy(),
        "transl": np.zeros((T, 3)),
    }


L_WRIST, R_WRIST = 20, 21


def _arm_rest(rest_joints: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """How far each rest-pose upper arm already hangs below horizontal (radians) [2], and
    the axes that bend each forearm forward, in the rest frame [2, 3].

    SMPL files rest in a T-pose, others (Anny-derived) may rest with lowered arms.
    """
    if rest_joints is None:
        return np.zeros(2), np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    drops, axes = [], []
    for shoulder, elbow, wrist in ((L_SHOULDER, L_ELBOW, L_WRIST), (R_SHOULDER, R_ELBOW, R_WRIST)):
        upper = rest_joints[elbow] - rest_joints[shoulder]
        drops.append(np.arctan2(-upper[1], abs(upper[0])))
        fore = rest_joints[wrist] - rest_joints[elbow]
        fore = fore / np.linalg.norm(fore)
        # Rotating about d x z moves the forearm direction d towards +z (forwards).
        axis = np.cross(fore, [0.0, 0.0, 1.0])
        axes.append(axis / np.linalg.norm(axis))
    return np.array(drops), np.stack(axes)


def body_sequence(n_frames: int, num_betas: int, seed: int, rest_joints: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """SMPL parameters of a walk in place with swinging, raising arms.

    Args:
        n_frames: timesteps T.
        num_betas: shape coefficients S of the model.
        seed: makes the subject's shape and motion.
        rest_joints: the model's rest-pose joints [24, 3], so arm angles are reached from
            whatever pose the file rests in (None: a T-pose).

    Returns:
        smplx-named arrays: ``betas`` [T, S], ``global_orient`` [T, 3], ``body_pose``
        [T, 69] (joints 1..23, axis-angle), ``transl`` [T, 3].
    """
    rng = np.random.default_rng(seed)
    t = _times(n_frames)
    T = len(t)
    deg = np.pi / 180
    betas = np.zeros(num_betas)
    betas[: min(10, num_betas)] = rng.normal(0.0, 0.7, min(10, num_betas))
    cycles = rng.uniform(1.5, 2.0)
    stride = np.sin(2 * np.pi * cycles * t + rng.uniform(0, 2 * np.pi))  # [T], -1..1
    pose = np.zeros((T, 24, 3))
    pose[:, L_HIP, 0] = -25 * deg * stride
    pose[:, R_HIP, 0] = 25 * deg * stride
    # Knees only flex (positive x swings the shin back), most while the leg swings forward.
    pose[:, L_KNEE, 0] = 30 * deg * np.clip(stride, 0, None) + 5 * deg
    pose[:, R_KNEE, 0] = 30 * deg * np.clip(-stride, 0, None) + 5 * deg
    pose[:, L_ANKLE, 0] = 8 * deg * stride
    pose[:, R_ANKLE, 0] = -8 * deg * stride
    pose[:, SPINE1, 1] = 6 * deg * stride
    pose[:, SPINE2, 0] = _wave(rng, t, 5 * deg)
    pose[:, NECK, 1] = _wave(rng, t, 15 * deg)
    pose[:, HEAD, 0] = _wave(rng, t, 10 * deg)
    # Lowering an arm is negative z for the left arm, positive for the right. Arms swing
    # against the legs and rise slowly between about 70 and 20 degrees below horizontal.
    drop, elbow_axes = _arm_rest(rest_joints)
    pose[:, L_SHOULDER, 2] = -(45 * deg + _wave(rng, t, 25 * deg) - drop[0])
    pose[:, R_SHOULDER, 2] = 45 * deg + _wave(rng, t, 25 * deg) - drop[1]
    pose[:, L_SHOULDER, 1] = 20 * deg * stride
    pose[:, R_SHOULDER, 1] = 20 * deg * stride
    pose[:, L_ELBOW] = (30 * deg + _wave(rng, t, 15 * deg))[:, None] * elbow_axes[0]
    pose[:, R_ELBOW] = (30 * deg + _wave(rng, t, 15 * deg))[:, None] * elbow_axes[1]
    global_orient = np.stack([np.zeros(T), _wave(rng, t, 20 * deg), np.zeros(T)], -1)
    return {
        "betas": np.repeat(betas[None], T, 0),
        "global_orient": global_orient,
        "body_pose": pose[:, 1:].reshape(T, 69),
        "transl": np.zeros((T, 3)),
    }
