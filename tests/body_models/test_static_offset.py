"""FLAME's ``static_offset``: NeRSemble/GaussianAvatars per-vertex rest offsets."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from avatarkit.body_models import build
from avatarkit.errors import AvatarkitError


def pose(B: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    names = ("global_orient", "neck_pose", "jaw_pose", "leye_pose", "reye_pose")
    out = {k: 0.3 * torch.randn(B, 3, generator=g, dtype=torch.float64) for k in names}
    out["betas"] = torch.randn(B, 300, generator=g, dtype=torch.float64)
    out["expression"] = torch.randn(B, 100, generator=g, dtype=torch.float64)
    return out


@pytest.fixture(scope="module")
def offset_file(flame_files, tmp_path_factory):
    """The procedural FLAME file with the offset baked into its template, and the offset."""
    data = dict(np.load(flame_files["npz"]))
    rng = np.random.default_rng(0)
    offset = rng.normal(0, 0.004, data["v_template"].shape).astype(np.float32).astype(np.float64)  # [V, 3]
    data["v_template"] = data["v_template"] + offset
    path = tmp_path_factory.mktemp("offset") / "generic_model.npz"
    np.savez(path, **data)
    return path, torch.as_tensor(offset)


def test_offset_is_a_template_edit(flame_files, offset_file):
    """Adding it is the same as a file whose template holds it (as GaussianAvatars adds it
    to the shaped template before the joints are regressed); in float64 to 1e-10."""
    path, offset = offset_file
    flame = build("flame", model_path=str(flame_files["npz"])).double()
    baked = build("flame", model_path=str(path)).double()
    inputs = pose(4, seed=1)
    out, expected = flame(**inputs, static_offset=offset[None]), baked(**inputs)
    for name in ("vertices", "joints", "joint_transforms", "v_shaped"):
        torch.testing.assert_close(getattr(out, name), getattr(expected, name), atol=1e-10, rtol=0)
    assert (out.joints - flame(**inputs).joints).abs().max() > 1e-4  # the joints do move with it


def test_flat_and_batched_forms(flame_files, offset_file):
    """[1, 3V] (how a dataset's parameters arrive) equals [1, V, 3], broadcast over the batch."""
    _, offset = offset_file
    flame = build("flame", model_path=str(flame_files["npz"])).double()
    inputs = pose(3, seed=2)
    expected = flame(**inputs, static_offset=offset.expand(3, -1, -1)).vertices
    torch.testing.assert_close(flame(**inputs, static_offset=offset.reshape(1, -1)).vertices, expected, atol=1e-12, rtol=0)


def test_offsets_of_the_mesh_without_teeth_are_padded(flame_files, offset_file):
    _, offset = offset_file
    flame = build("flame", model_path=str(flame_files["npz"]), teeth=True).double()
    V0 = offset.shape[0]
    padded = torch.cat([offset, torch.zeros(flame.num_vertices - V0, 3, dtype=offset.dtype)])[None]
    inputs = pose(2, seed=3)
    torch.testing.assert_close(flame(**inputs, static_offset=offset[None]).vertices,
                               flame(**inputs, static_offset=padded).vertices, atol=1e-12, rtol=0)  # fmt: skip
    with pytest.raises(AvatarkitError, match=r"static_offset.*V ≤ "):
        flame(static_offset=torch.zeros(1, flame.num_vertices + 1, 3))
    with pytest.raises(AvatarkitError, match="static_offset"):
        flame(static_offset=torch.zeros(1, 10, 4))


def test_the_cage_passes_it_to_its_source(flame_files, offset_file):
    _, offset = offset_file
    cage = build("cage", source="flame", model_path=str(flame_files["npz"]), num_vertices=200)
    body = cage.source(static_offset=offset[None].float())
    torch.testing.assert_close(cage(static_offset=offset[None].float()).v_shaped, cage.cluster_mean(body.v_shaped))


def test_a_nersemble_parameter_file_reaches_flame(flame_files, offset_file, tmp_path):
    """GaussianAvatars' per-timestep npz ([1, V, 3] offset) → the dataset's smplx names →
    the trainer's batch-1 arguments → FLAME, the offset applied."""
    from avatarkit.data.nersemble import flame_npz_to_smplx
    from avatarkit.avatar.avatar import body_args

    _, offset = offset_file
    g = torch.Generator().manual_seed(4)
    npz = {k: 0.2 * torch.randn(1, 3, generator=g).numpy() for k in ("translation", "rotation", "neck_pose", "jaw_pose")}
    npz |= {"eyes_pose": np.zeros((1, 6)), "shape": torch.randn(300, generator=g).numpy(),
            "expr": torch.randn(1, 100, generator=g).numpy(), "static_offset": offset[None].numpy()}  # fmt: skip
    args = body_args(flame_npz_to_smplx(npz, tmp_path / "00000.npz"), torch.float32)
    flame = build("flame", model_path=str(flame_files["npz"]))
    without = {k: v for k, v in args.items() if k != "static_offset"}
    expected = flame(**without, static_offset=offset[None].float()).vertices
    torch.testing.assert_close(flame(**args).vertices, expected)
    assert (expected - flame(**without).vertices).abs().max() > 1e-3
