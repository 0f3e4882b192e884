"""Acceptance: an exported posed frame, read back by independent code, renders as the avatar does.

The PLY is decoded with plyfile and the .splat with numpy, here, from the published layouts
(not with the writers' code), then rendered by the rasterizer and compared with the
avatar's own render of that frame through every held-out camera.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import torch
from plyfile import PlyData

from avatarkit.export.ply import write_ply
from avatarkit.gaussians import CovarianceGaussians
from avatarkit.avatar.poses import dataset_pose
from avatarkit.avatar.source import open_source
from tiny_avatars import psnr, render_plain

SH_C0 = 0.28209479177387814
#: .splat stores colour and opacity as 8 bits (rounded) and rotations as 8-bit
#: quaternion components: each colour is off by up to 0.5/255, opacity the same,
#: rotations by up to ~0.5°. It also drops view-dependent
#: colour, which the tiny avatar does not have yet (its SH rest terms are still 0).
#: Measured: 57-59 dB here; 50-51 dB for a 2,000-step head against its DC-only render.
#: 45 dB keeps a margin for other subjects and still fails any decoding error (a swapped
#: channel or an unnormalised quaternion costs > 20 dB).
SPLAT_MIN_PSNR = 45.0


def avatarkit(*args: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "avatarkit", *args], cwd=cwd, capture_output=True, text=True, timeout=600)


def read_inria_ply(path):
    """Activated Gaussians from an INRIA PLY, decoded from the layout's description."""
    v = PlyData.read(str(path))["vertex"]
    names = [p.name for p in v.properties]
    rest = [n for n in names if n.startswith("f_rest_")]
    k = len(rest) // 3 + 1
    degree = int(round(np.sqrt(k))) - 1
    col = lambda *keys: np.stack([np.asarray(v[key], np.float64) for key in keys], -1)  # noqa: E731
    rest_sh = col(*[f"f_rest_{i}" for i in range(len(rest))]).reshape(-1, 3, k - 1).transpose(0, 2, 1)  # channel-major
    sh = np.concatenate([col("f_dc_0", "f_dc_1", "f_dc_2")[:, None], rest_sh], 1)
    quats = col("rot_0", "rot_1", "rot_2", "rot_3")
    return {
        "means": col("x", "y", "z"),
        "quats": quats / np.linalg.norm(quats, axis=1, keepdims=True),
        "scales": np.exp(col("scale_0", "scale_1", "scale_2")),
        "opacities": 1 / (1 + np.exp(-col("opacity")[:, 0])),
        "sh": sh,
        "degree": degree,
    }


def read_splat(path):
    """Records of an antimatter15 .splat file, decoded from the layout's description."""
    raw = np.frombuffer(path.read_bytes(), np.uint8)
    assert raw.size % 32 == 0
    rec = raw.reshape(-1, 32)
    floats = rec[:, :24].copy().view("<f4").reshape(-1, 6).astype(np.float64)
    rgba = rec[:, 24:28].astype(np.float64) / 255
    q = (rec[:, 28:32].astype(np.float64) - 128) / 128
    return {"means": floats[:, :3], "scales": floats[:, 3:], "rgb": rgba[:, :3], "opacities": rgba[:, 3],
            "quats": q / np.linalg.norm(q, axis=1, keepdims=True), "bytes": rec}  # fmt: skip


def avatar_renders(source, pose, frames):
    _, gs = source.posed(pose)
    bg = torch.tensor(source.background, dtype=torch.float32)
    with torch.no_grad():
        return [source.avatar.render(gs, f, bg).rgb.numpy() for f in frames]


def test_exported_ply_and_splat_render_like_the_avatar(tiny_run, tmp_path):
    proc = avatarkit("export", f"run={tiny_run}", "format=[ply,splat]", "split=test", f"out={tmp_path / 'frame'}",
                     cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    source = open_source(str(tiny_run))
    pose = dataset_pose(source, "test", None)
    frames = source.frames("test") + source.frames("val")
    refs = avatar_renders(source, pose, frames)

    ply = read_inria_ply(tmp_path / "frame.ply")
    assert ply["degree"] == source.sh_degree == 3 and len(ply["means"]) == len(source.avatar.gaussians)
    for frame, ref in zip(frames, refs):
        img = render_plain(ply["means"], ply["quats"], ply["scales"], ply["opacities"], ply["sh"], ply["degree"],
                           frame, source.background)  # fmt: skip
        assert psnr(img, ref) > 50.0, (frame.split, frame.camera, psnr(img, ref))

    splat = read_splat(tmp_path / "frame.splat")
    assert len(splat["means"]) == len(ply["means"])
    # The records are the spec's quantisation of the PLY's Gaussians (matched by position) ...
    mine, theirs = np.lexsort(splat["means"].T[::-1]), np.lexsort(ply["means"].T[::-1])
    np.testing.assert_allclose(splat["means"][mine], ply["means"][theirs], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(splat["scales"][mine], ply["scales"][theirs], rtol=1e-5)
    rgba = np.concatenate([0.5 + SH_C0 * ply["sh"][theirs, 0], ply["opacities"][theirs, None]], 1)
    want = np.clip(np.rint(rgba * 255), 0, 255).astype(np.uint8)
    assert np.abs(splat["bytes"][mine, 24:28].astype(int) - want).max() <= 1  # float32 vs float64 at a boundary
    q = ply["quats"][theirs]
    assert np.abs(splat["bytes"][mine, 28:32].astype(int) - np.clip(np.rint(q * 128 + 128), 0, 255).astype(np.uint8)).max() <= 1
    # ... in the spec's order: largest scale_0·scale_1·scale_2·opacity first.
    size = np.empty(len(mine))
    size[mine] = (ply["scales"].prod(1) * ply["opacities"])[theirs]  # each record's unquantised size
    assert (np.diff(size) <= 1e-5 * size[:-1]).all()  # float32 log/exp rounding only
    for frame, ref in zip(frames, refs):
        colours = splat["rgb"]
        img = render_plain(splat["means"], splat["quats"], splat["scales"], splat["opacities"], colours, None,
                           frame, source.background)  # fmt: skip
        assert psnr(img, ref) > SPLAT_MIN_PSNR, (frame.split, frame.camera, psnr(img, ref))


def test_covariances_and_sh_frames_are_baked(tiny_gart, tmp_path):
    """GART: Σ from a non-orthonormal LBS blend and degree-1 SH in per-Gaussian frames."""
    source = open_source(str(tiny_gart))
    g = source.avatar.gaussians
    # Strong view dependence, so a wrong SH rotation would show (measured > 50 dB, unrotated < 40).
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        g.params["sh_rest"].copy_(torch.randn(g["sh_rest"].shape, generator=gen) * 0.4)
    pose = dataset_pose(source, "test", None)
    _, gs = source.posed(pose)
    assert isinstance(gs, CovarianceGaussians) and gs.sh_frames is not None and source.sh_degree == 1
    write_ply(tmp_path / "gart.ply", gs, source.sh_degree)
    ply = read_inria_ply(tmp_path / "gart.ply")
    assert ply["degree"] == 1
    frames = source.frames("test") + source.frames("val")[:2]
    for frame, ref in zip(frames, avatar_renders(source, pose, frames)):
        img = render_plain(ply["means"], ply["quats"], ply["scales"], ply["opacities"], ply["sh"], 1,
                           frame, source.background)  # fmt: skip
        assert psnr(img, ref) > 50.0, (frame.split, frame.camera, psnr(img, ref))
    # Exporting the SH unrotated (as GART's own exporter does) is visibly wrong: the test can tell.
    unrotated = torch.cat([g["sh_dc"], g["sh_rest"]], 1).detach().numpy()
    naive = render_plain(ply["means"], ply["quats"], ply["scales"], ply["opacities"], unrotated, 1, frames[0],
                         source.background)  # fmt: skip
    assert psnr(naive, avatar_renders(source, pose, frames[:1])[0]) < 40.0
