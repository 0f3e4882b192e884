"""smplx reference models loaded from the same generated files, and random inputs."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import smplx
import torch

# The 5 face keypoints smplx appends by vertex id; the generated meshes are small, so
# point them at vertex 0 (the comparison uses the body's own joints only).
FACE_IDS = {k: 0 for k in ("nose", "reye", "leye", "rear", "lear")}
NO_EXTRAS = dict(vertex_ids=FACE_IDS, use_hands=False, use_feet_keypoints=False)


def smplx_flame(npz: Path, folder: Path, dtype: torch.dtype, num_betas: int = 300, num_expression: int = 100):
    """smplx's FLAME from a folder holding a chumpy-free copy of ``npz`` and an embedding."""
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "FLAME_NEUTRAL.pkl", "wb") as f:
        pickle.dump(dict(np.load(npz)), f)
    with open(folder / "flame_static_embedding.pkl", "wb") as f:
        pickle.dump({"lmk_face_idx": np.arange(51), "lmk_b_coords": np.full((51, 3), 1 / 3)}, f)
    return smplx.FLAME(model_path=str(folder), num_betas=num_betas, num_expression_coeffs=num_expression,
                       dtype=dtype, **NO_EXTRAS)  # fmt: skip


def smplx_smpl(npz: Path, dtype: torch.dtype, num_betas: int = 10):
    """smplx's SMPL from ``npz`` (its loader would unpickle; a data struct avoids that)."""
    data = smplx.utils.Struct(**dict(np.load(npz)))
    return smplx.SMPL(model_path=str(npz.parent), data_struct=data, num_betas=num_betas, dtype=dtype, **NO_EXTRAS)


def random_inputs(sizes: dict[str, int], batch: int, dtype: torch.dtype, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random inputs (poses within about ±1 rad), leaves that require grad."""
    g = torch.Generator().manual_seed(seed)
    scale = {"betas": 1.0, "expression": 1.0, "transl": 0.3}
    return {name: (torch.randn(batch, n, generator=g, dtype=dtype) * scale.get(name, 0.4)).requires_grad_()
            for name, n in sizes.items()}  # fmt: skip


FLAME_SIZES = {"betas": 300, "expression": 100, "global_orient": 3, "neck_pose": 3, "jaw_pose": 3,
               "leye_pose": 3, "reye_pose": 3, "transl": 3}  # fmt: skip
SMPL_SIZES = {"betas": 10, "global_orient": 3, "body_pose": 69, "transl": 3}
