"""SMPL and FLAME give smplx's vertices, joints and gradients from the same model file."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("smplx")

from avatarkit.body_models import build  # noqa: E402
from smplx_ref import FLAME_SIZES, SMPL_SIZES, random_inputs, smplx_flame, smplx_smpl  # noqa: E402

TOL = {torch.float32: 1e-5, torch.float64: 1e-10}
BATCH = 8


def _close(ours: torch.Tensor, ref: torch.Tensor, dtype: torch.dtype, what: str) -> None:
    scale = max(1.0, ref.abs().max().item())  # gradients are not metre-sized
    err = (ours - ref).abs().max().item()
    assert err <= TOL[dtype] * scale, f"{what}: max error {err:.3g} (scale {scale:.3g})"


def _compare(ours, ref, inputs: dict[str, torch.Tensor], dtype: torch.dtype, num_joints: int) -> None:
    mine, theirs = ours(**inputs), ref(**inputs)
    _close(mine.vertices, theirs.vertices, dtype, "vertices")
    _close(mine.joints, theirs.joints[:, :num_joints], dtype, "joints")
    if mine.landmarks is not None:  # smplx appends them to its FLAME joints
        _close(mine.landmarks, theirs.joints[:, num_joints:], dtype, "landmarks")
    weights = torch.randn_like(mine.vertices)  # a generic loss touches every output direction
    joint_w = torch.randn_like(mine.joints)
    grads = [torch.autograd.grad((out.vertices * weights).sum() + (out.joints[:, :num_joints] * joint_w).sum(),
                                 list(inputs.values())) for out in (mine, theirs)]  # fmt: skip
    for name, a, b in zip(inputs, *grads):
        _close(a, b, dtype, f"d/d{name}")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_flame_matches_smplx(flame_files, tmp_path, dtype):
    ref = smplx_flame(flame_files["npz"], tmp_path / "smplx", dtype)
    embedding = tmp_path / "smplx" / "flame_static_embedding.pkl"
    ours = build("flame", model_path=str(flame_files["pkl"]), landmark_path=str(embedding)).to(dtype)
    _compare(ours, ref, random_inputs(FLAME_SIZES, BATCH, dtype), dtype, num_joints=5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_smpl_matches_smplx(smpl_files, dtype):
    ref = smplx_smpl(smpl_files["npz"], dtype)
    ours = build("smpl", model_path=str(smpl_files["pkl"])).to(dtype)
    _compare(ours, ref, random_inputs(SMPL_SIZES, BATCH, dtype), dtype, num_joints=24)


def test_rotation_matrix_poses_match_smplx(smpl_files):
    """Poses given as matrices take smplx's ``pose2rot=False`` path to the same result."""
    dtype = torch.float64
    ref = smplx_smpl(smpl_files["npz"], dtype)
    ours = build("smpl", model_path=str(smpl_files["npz"])).to(dtype)
    inputs = random_inputs(SMPL_SIZES, BATCH, dtype, seed=1)
    from avatarkit.body_models.lbs import rodrigues

    mats = {k: rodrigues(v.detach().reshape(BATCH, -1, 3)) for k, v in inputs.items() if k in ("global_orient", "body_pose")}
    mine = ours(betas=inputs["betas"], transl=inputs["transl"], **mats)
    theirs = ref(betas=inputs["betas"], transl=inputs["transl"], pose2rot=False, **mats)
    _close(mine.vertices, theirs.vertices, dtype, "vertices")


def test_anny_derived_flame_matches_smplx(tmp_path):
    """The Anny-derived default FLAME file is a valid FLAME file for smplx too."""
    pytest.importorskip("anny")
    from avatarkit.body_models.files import default_model_file, save
    from avatarkit.body_models.model_file import load_model_file

    data = load_model_file(default_model_file("flame"), 5)
    npz = tmp_path / "anny_flame.npz"
    save({k: v for k, v in data.items() if k not in ("bs_style", "bs_type")}, npz, "npz")
    ref = smplx_flame(npz, tmp_path / "smplx", torch.float64)
    ours = build("flame", model_path=str(npz)).to(torch.float64)
    inputs = random_inputs(FLAME_SIZES, BATCH, torch.float64)
    _close(ours(**inputs).vertices, ref(**inputs).vertices, torch.float64, "vertices")
