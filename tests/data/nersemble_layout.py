"""Small hand-written datasets in the GaussianAvatars layout, for loader tests."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

W, H = 8, 6
ANGLE_X = 0.9


def flame_npz(t: int) -> dict[str, np.ndarray]:
    """GaussianAvatars' per-timestep FLAME keys and shapes, with values that identify ``t``."""
    r = np.random.default_rng(t)
    return {
        "translation": r.normal(size=(1, 3)),
        "rotation": r.normal(size=(1, 3)),
        "neck_pose": r.normal(size=(1, 3)),
        "jaw_pose": r.normal(size=(1, 3)),
        "eyes_pose": r.normal(size=(1, 6)),
        "shape": r.normal(size=300),
        "expr": r.normal(size=(1, 100)),
    }


def gl_camera(position: np.ndarray) -> np.ndarray:
    """OpenGL camera-to-world at ``position`` looking down world -z (axes aligned). [4, 4]"""
    c2w = np.eye(4)
    c2w[:3, 3] = position
    return c2w


def write_image(path: Path, rgba: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.round(rgba * 255).astype(np.uint8)[..., [2, 1, 0, 3]])


def write_ga_dataset(root: Path, test_restarts_timesteps: bool = True) -> Path:
    """Two train timesteps x two cameras, one val camera, one test timestep.

    Train frames give ``camera_angle_x`` only and omit the ``.png`` suffix, as Blender
    exports do; the test split numbers its timesteps from 0 again, as GaussianAvatars'
    test sequences may.
    """
    rng = np.random.default_rng(0)
    splits = {"train": [(0, 0), (0, 1), (1, 0), (1, 1)], "val": [(0, 2), (1, 2)], "test": [(0, 0)]}
    for split, pairs in splits.items():
        frames = []
        for t, c in pairs:
            name = f"{split}_{t:03d}_{c:02d}"
            write_image(root / "images" / f"{name}.png", rng.uniform(size=(H, W, 4)))
            mask = (rng.uniform(size=(H, W)) > 0.5).astype(np.uint8) * 255
            (root / "fg_masks").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / "fg_masks" / f"{name}.png"), mask)
            param = f"flame_param/{split if split == 'test' else 'seq'}_{t:03d}.npz"
            (root / "flame_param").mkdir(exist_ok=True)
            np.savez(root / param, **flame_npz(100 + t if split == "test" else t))
            frame = {
                "file_path": f"images/{name}" if split == "train" else f"images/{name}.png",
                "fg_mask_path": f"fg_masks/{name}.png",
                "transform_matrix": gl_camera(np.array([0.3 * c, 0.0, 2.0])).tolist(),
                "camera_angle_x": ANGLE_X,
                "w": W,
                "h": H,
                "timestep_index": t if (split != "test" or test_restarts_timesteps) else 2 + t,
                "camera_index": c,
                "flame_param_path": param,
            }
            if split == "val":
                frame.update(fl_x=10.0, fl_y=11.0, cx=4.5, cy=2.5)
            frames.append(frame)
        (root / f"transforms_{split}.json").write_text(json.dumps({"frames": frames}))
    np.savez(root / "canonical_flame_param.npz", **flame_npz(999))
    return root
