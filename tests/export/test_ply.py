"""The PLY writer follows the INRIA 3DGS layout, read back with plyfile."""

import numpy as np
import torch
from plyfile import PlyData

from avatarkit.export.ply import property_names, write_ply
from avatarkit.gaussians import Gaussians


def test_header_order_and_values_round_trip(tmp_path):
    n, degree = 7, 3
    g = torch.Generator().manual_seed(0)
    gs = Gaussians(
        means=torch.randn(n, 3, generator=g),
        opacities=torch.rand(n, generator=g) * 0.9 + 0.05,
        quats=torch.randn(n, 4, generator=g),
        scales=torch.rand(n, 3, generator=g) + 0.01,
        sh=torch.randn(n, 16, 3, generator=g),
    )
    path = tmp_path / "a.ply"
    assert write_ply(path, gs, degree) == n
    ply = PlyData.read(str(path))
    v = ply["vertex"]
    # The reference order, written out from the layout's description.
    expected = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    expected += [f"f_rest_{i}" for i in range(45)]
    expected += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert [p.name for p in v.properties] == expected == property_names(degree)
    assert all(p.val_dtype in ("float32", "f4") for p in v.properties)
    assert ply.byte_order == "<" and not ply.text
    np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], 1), gs.means.numpy(), rtol=1e-6)
    np.testing.assert_allclose(1 / (1 + np.exp(-v["opacity"])), gs.opacities.numpy(), rtol=1e-5)
    np.testing.assert_allclose(np.exp(np.stack([v[f"scale_{i}"] for i in range(3)], 1)), gs.scales.numpy(), rtol=1e-5)
    q = gs.quats / gs.quats.norm(dim=-1, keepdim=True)
    np.testing.assert_allclose(np.stack([v[f"rot_{i}"] for i in range(4)], 1), q.numpy(), rtol=1e-5, atol=1e-6)
    # Channel-major rest coefficients: all 15 red ones first, then green, then blue.
    rest = np.stack([v[f"f_rest_{i}"] for i in range(45)], 1).reshape(n, 3, 15)
    np.testing.assert_allclose(rest, gs.sh[:, 1:].transpose(1, 2).numpy(), rtol=1e-6)
    np.testing.assert_allclose(np.stack([v[f"f_dc_{i}"] for i in range(3)], 1), gs.sh[:, 0].numpy(), rtol=1e-6)
