"""The PLY writer follows the INRIA 3DGS layout, read back with plyfile."""

import numpy as np
import pytest
import torch
from plyfile import PlyData

from avatarkit.export.ply import property_names, read_ply, write_ply
from avatarkit.gaussians import QuatScaleGaussians


def spec_header(n: int, degree: int) -> str:
    """The header the INRIA reference writes, from the layout's description (ecosystem.md §4)."""
    props = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    props += [f"f_rest_{i}" for i in range(3 * ((degree + 1) ** 2 - 1))]
    props += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    lines = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    lines += [f"property float {p}" for p in props]
    return "\n".join([*lines, "end_header"]) + "\n"


def random_gaussians(n: int, k: int, seed: int = 0) -> QuatScaleGaussians:
    g = torch.Generator().manual_seed(seed)
    return QuatScaleGaussians(
        means=torch.randn(n, 3, generator=g),
        opacities=torch.rand(n, generator=g) * 0.9 + 0.05,
        quats=torch.randn(n, 4, generator=g),
        scales=torch.rand(n, 3, generator=g) + 0.01,
        sh=torch.randn(n, k, 3, generator=g),
    )


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_header_matches_the_inria_layout_property_by_property(tmp_path, degree):
    n = 5
    path = tmp_path / "a.ply"
    write_ply(path, random_gaussians(n, (degree + 1) ** 2), degree)
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    written, expected = raw[:end].decode("ascii").splitlines(), spec_header(n, degree).splitlines()
    for i, (got, want) in enumerate(zip(written, expected)):
        assert got == want, f"header line {i}: {got!r} != {want!r}"
    assert len(written) == len(expected)
    n_props = len(expected) - 4
    assert len(raw) - end == n * n_props * 4  # float32 records, nothing else after the header


def test_header_order_and_values_round_trip(tmp_path):
    n, degree = 7, 3
    gs = random_gaussians(n, 16)
    path = tmp_path / "a.ply"
    assert write_ply(path, gs, degree) == n
    ply = PlyData.read(str(path))
    v = ply["vertex"]
    expected = spec_header(n, degree).splitlines()[3:-1]
    assert [f"property float {p.name}" for p in v.properties] == expected
    assert [p.name for p in v.properties] == property_names(degree)
    assert all(p.val_dtype in ("float32", "f4") for p in v.properties)
    assert ply.byte_order == "<" and not ply.text
    np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], 1), gs.means.numpy(), rtol=1e-6)
    np.testing.assert_allclose(np.stack([v["nx"], v["ny"], v["nz"]], 1), 0.0)
    np.testing.assert_allclose(1 / (1 + np.exp(-v["opacity"])), gs.opacities.numpy(), rtol=1e-5)
    np.testing.assert_allclose(np.exp(np.stack([v[f"scale_{i}"] for i in range(3)], 1)), gs.scales.numpy(), rtol=1e-5)
    q = gs.quats / gs.quats.norm(dim=-1, keepdim=True)
    np.testing.assert_allclose(np.stack([v[f"rot_{i}"] for i in range(4)], 1), q.numpy(), rtol=1e-5, atol=1e-6)
    # Channel-major rest coefficients: all 15 red ones first, then green, then blue.
    rest = np.stack([v[f"f_rest_{i}"] for i in range(45)], 1).reshape(n, 3, 15)
    np.testing.assert_allclose(rest, gs.sh[:, 1:].transpose(1, 2).numpy(), rtol=1e-6)
    np.testing.assert_allclose(np.stack([v[f"f_dc_{i}"] for i in range(3)], 1), gs.sh[:, 0].numpy(), rtol=1e-6)


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
def test_reader_inverts_the_writer(tmp_path, sh_degree):
    gs = random_gaussians(9, (sh_degree + 1) ** 2)
    write_ply(tmp_path / "b.ply", gs, sh_degree)
    back, degree = read_ply(tmp_path / "b.ply")
    assert degree == sh_degree
    np.testing.assert_allclose(back.sh.numpy(), gs.sh.numpy(), rtol=1e-6)
    np.testing.assert_allclose(back.scales.numpy(), gs.scales.numpy(), rtol=1e-5)
    np.testing.assert_allclose(back.opacities.numpy(), gs.opacities.numpy(), rtol=1e-5)


def test_non_finite_gaussians_are_refused(tmp_path):
    from avatarkit.errors import AvatarkitError

    gs = random_gaussians(4, 1)
    gs.means[2, 0] = float("nan")
    with pytest.raises(AvatarkitError, match="1 of 4 Gaussians have NaN"):
        write_ply(tmp_path / "c.ply", gs, 0)
    assert not (tmp_path / "c.ply").exists()


@pytest.mark.parametrize("fmt,rows", [("binary_little_endian", 10**9), ("binary_big_endian", 10**14), ("ascii", 10**9)])
def test_declared_rows_past_the_file_are_refused_before_reading(tmp_path, fmt, rows):
    """An ASCII file that declared 10^9 vertices made plyfile ask for 63 GiB; the header's
    counts are now checked against the file's size first."""
    from avatarkit.errors import AvatarkitError

    header = spec_header(rows, 0).replace("binary_little_endian", fmt)
    path = tmp_path / "big.ply"
    path.write_bytes(header.encode() + b"0 " * 17 * 2)
    with pytest.raises(AvatarkitError, match=rf"big.ply: the header declares {rows} 'vertex' rows, at least \d+ bytes, "
                                              r"and the file holds 68 after its header"):  # fmt: skip
        read_ply(path)


def test_header_without_end_is_refused(tmp_path):
    from avatarkit.errors import AvatarkitError

    path = tmp_path / "endless.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\n" + b"comment padding\n" * 10_000)
    with pytest.raises(AvatarkitError, match="endless.ply: no 'end_header' in the first 65536 bytes"):
        read_ply(path)
