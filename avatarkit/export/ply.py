"""The INRIA 3DGS PLY layout: what SuperSplat, antimatter15 and gsplat viewers read."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement

from avatarkit.atomic import replacing
from avatarkit.errors import AvatarkitError
from avatarkit.export.bake import bake
from avatarkit.gaussians import Gaussians, QuatScaleGaussians, inverse_sigmoid

#: f_rest property counts of SH degrees 0..3, from which readers infer the degree.
REST_COUNTS = {3 * ((d + 1) ** 2 - 1): d for d in range(4)}


def property_names(sh_degree: int) -> list[str]:
    """Vertex properties in the reference order for SH degree ``sh_degree``."""
    rest = 3 * ((sh_degree + 1) ** 2 - 1)
    return [
        "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2",
        *[f"f_rest_{i}" for i in range(rest)],
        "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
    ]  # fmt: skip


def write_ply(path: Path, gs: Gaussians, sh_degree: int) -> int:
    """Writes world-space Gaussians; returns how many were written.

    Opacity is stored as a logit, scale as a log, rotation as a wxyz quaternion, and the
    SH rest coefficients channel-major (every R coefficient, then G, then B). Covariances
    and SH in per-Gaussian frames are baked first (:func:`avatarkit.export.bake.bake`).

    Args:
        path: target file.
        gs: world-space Gaussians of one frame. [N, ·]
        sh_degree: the SH degree to store (the avatar's).
    """
    baked = bake(gs, sh_degree)
    gs, sh_degree = baked.gaussians, baked.sh_degree
    k = (sh_degree + 1) ** 2
    sh = gs.sh[:, :k].double()  # [N, k, 3]
    n = sh.shape[0]
    opac = gs.opacities.double().clamp(1e-6, 1 - 1e-6)
    cols = [
        gs.means.double(),
        torch.zeros(n, 3, dtype=torch.float64, device=sh.device),
        sh[:, 0],
        sh[:, 1:].transpose(1, 2).reshape(n, -1),  # [N, 3·(k-1)] channel-major
        inverse_sigmoid(opac)[:, None],
        gs.scales.double().clamp_min(1e-12).log(),
        gs.quats.double(),
    ]
    values = torch.cat(cols, dim=1).cpu().numpy().astype(np.float32)  # [N, P]
    if not np.isfinite(values).all():
        bad = int((~np.isfinite(values).all(1)).sum())
        raise AvatarkitError(f"{path}: {bad} of {n} Gaussians have NaN/Inf attributes; nothing written")
    names = property_names(sh_degree)
    vertex = np.empty(n, dtype=[(name, "<f4") for name in names])
    for i, name in enumerate(names):
        vertex[name] = values[:, i]
    with replacing(Path(path)) as tmp:
        PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<").write(str(tmp))
    return n


#: Bytes of each PLY scalar type, by both of its names.
_TYPE_BYTES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
               "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}  # fmt: skip
#: A 3DGS PLY header is about 2 KiB; a longer one is refused rather than read line by line.
MAX_HEADER_BYTES = 1 << 16


def check_declared_rows(path: Path) -> None:
    """Refuses a PLY whose header declares more rows than its body can hold, before plyfile
    allocates them (an ASCII file that declared 10^9 vertices asked for 63 GiB).

    A binary row takes the sum of its properties' sizes (a list at least its count's); an
    ASCII row at least two bytes a property (a digit and a separator). A file that is not a
    PLY at all is left to plyfile, which says so.
    """
    with open(path, "rb") as f:
        head = f.read(MAX_HEADER_BYTES)
    if not head.startswith(b"ply"):
        return
    end = head.find(b"end_header")
    if end < 0:
        raise AvatarkitError(f"{path}: no 'end_header' in the first {MAX_HEADER_BYTES} bytes; not a PLY header")
    newline = head.find(b"\n", end)
    body = path.stat().st_size - (newline + 1 if newline >= 0 else len(head))
    ascii_rows, elements = False, []  # elements: [name, declared rows, least bytes a row]
    for words in (line.split() for line in head[:end].decode("ascii", "replace").splitlines()):
        if words[:1] == ["format"] and len(words) > 1:
            ascii_rows = words[1] == "ascii"
        elif words[:1] == ["element"] and len(words) == 3 and words[2].isdigit():
            elements.append([words[1], int(words[2]), 0])
        elif words[:1] == ["property"] and len(words) > 2 and elements:
            elements[-1][2] += 2 if ascii_rows else _TYPE_BYTES.get(words[2] if words[1] == "list" else words[1], 1)
    need = sum(rows * max(row_bytes, 1) for _, rows, row_bytes in elements)
    if need > body:
        declared = ", ".join(f"{rows} '{name}'" for name, rows, _ in elements)
        raise AvatarkitError(f"{path}: the header declares {declared} rows, at least {need} bytes, and the file holds "
                             f"{body} after its header; truncated or damaged")  # fmt: skip


def read_ply(path: Path) -> tuple[QuatScaleGaussians, int]:
    """Reads an INRIA 3DGS PLY into activated world-space Gaussians and their SH degree."""
    check_declared_rows(Path(path))
    try:
        vertex = PlyData.read(str(path))["vertex"]
    except Exception as exc:  # plyfile raises several types for torn or foreign files
        raise AvatarkitError(f"{path}: not a readable PLY with a 'vertex' element ({exc})") from exc
    names = [p.name for p in vertex.properties]
    rest = sum(1 for name in names if name.startswith("f_rest_"))
    if rest not in REST_COUNTS:
        raise AvatarkitError(f"{path}: {rest} f_rest properties; a 3DGS PLY has one of {sorted(REST_COUNTS)}")
    degree = REST_COUNTS[rest]
    missing = [name for name in property_names(degree) if name not in names and name not in ("nx", "ny", "nz")]
    if missing:
        raise AvatarkitError(f"{path}: not a 3DGS PLY, missing properties {missing[:6]}")

    def cols(*keys: str) -> torch.Tensor:
        return torch.from_numpy(np.stack([np.asarray(vertex[k], np.float32) for k in keys], -1))  # cpu: read from a file; the caller moves what it uses

    n, k = len(vertex.data), (degree + 1) ** 2
    dc = cols("f_dc_0", "f_dc_1", "f_dc_2")[:, None]  # [N, 1, 3]
    rest_sh = torch.zeros(n, 0, 3)  # [N, k-1, 3]; cpu: read from a file; the caller moves what it uses
    if rest:
        rest_sh = cols(*[f"f_rest_{i}" for i in range(rest)]).reshape(n, 3, k - 1).transpose(1, 2)
    gs = QuatScaleGaussians(
        means=cols("x", "y", "z"),
        opacities=torch.sigmoid(cols("opacity")[:, 0]),
        quats=torch.nn.functional.normalize(cols("rot_0", "rot_1", "rot_2", "rot_3"), dim=-1),
        scales=cols("scale_0", "scale_1", "scale_2").exp(),
        sh=torch.cat([dc, rest_sh], 1),
    )
    return gs, degree
