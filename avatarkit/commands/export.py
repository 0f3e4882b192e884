"""``avatarkit export run=DIR|FILE``: world-space splats of a pose, the posed mesh, the avatar file."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, ListConfig

from avatarkit.cli import check_settings, reports_errors
from avatarkit.errors import AvatarkitError
from avatarkit.export.mesh import MESH_FORMATS, write_mesh
from avatarkit.export.bake import bake
from avatarkit.export.ply import write_ply
from avatarkit.avatar.poses import select_pose
from avatarkit.avatar.source import open_source, save_avatar
from avatarkit.devices import resolve_device
from avatarkit.export.splat import write_splat

FORMATS = ("ply", "splat", "mesh", "avatar")


def plain_name(value: Any, fallback: str) -> str:
    """A value read from a file made safe as part of a file name: letters, digits, ``._+-``.

    Separators, ``..`` and anything else are replaced, so a crafted ``method_name`` such as
    ``../../x`` cannot place an output outside its folder.
    """
    text = re.sub(r"[^A-Za-z0-9._+-]", "_", str(value or "")).lstrip(".")
    return text or fallback


def formats_of(value) -> list[str]:
    """The ``format`` setting as a list: one name or a list of them."""
    names = list(value) if isinstance(value, (list, tuple, ListConfig)) else [str(value)]
    bad = [n for n in names if n not in FORMATS]
    if bad or not names:
        raise AvatarkitError(f"format must be one of {list(FORMATS)} or a list of them, got {names}")
    return names


def out_path(fmt: str, cfg: DictConfig, default_dir: Path, stem: str, avatar_name: str, several: bool) -> Path:
    """Where one format goes: ``out`` itself, ``out``'s stem with the format's suffix, or a default."""
    suffix = {"ply": ".ply", "splat": ".splat", "mesh": f"_mesh.{cfg.mesh_format}", "avatar": ".avatar"}[fmt]
    if cfg.out and not several:
        return Path(cfg.out)
    if cfg.out:
        out = Path(cfg.out)
        return out.with_name(out.stem + suffix)
    return default_dir / (avatar_name + ".avatar" if fmt == "avatar" else stem + suffix)


@hydra.main(version_base="1.3", config_path="pkg://avatarkit.conf", config_name="export")
@reports_errors
def main(cfg: DictConfig) -> None:
    check_settings(cfg, integers=("pose_index", "timestep"), optional=("timestep",))
    formats = formats_of(cfg.format)
    if cfg.mesh_format not in MESH_FORMATS:
        raise AvatarkitError(f"mesh_format must be one of {list(MESH_FORMATS)}, got {cfg.mesh_format!r}")
    source = open_source(str(cfg.run), cfg.outputs, body_model_path=cfg.body_model_path,
                         device=resolve_device(cfg.device))  # fmt: skip
    # Names from inside the avatar's config are names, never paths.
    name = f"{plain_name(source.cfg.get('method_name'), 'avatar')}_{plain_name(source.cfg.get('subject'), 'subject')}"
    default_dir = source.out_dir("export")
    several = len(formats) > 1
    posed = [f for f in formats if f != "avatar"]
    if posed:
        pose, notes = select_pose(source, cfg.split, cfg.timestep, cfg.pose_file, int(cfg.pose_index), cfg.canonical)
        body_out, gs = source.posed(pose)
        baked = bake(gs, source.sh_degree)
        for note in notes + baked.notes:
            print(f"note: {note}")
        for fmt in posed:
            out = out_path(fmt, cfg, default_dir, pose.label, name, several)
            if fmt == "ply":
                n = write_ply(out, baked.gaussians, baked.sh_degree)
                print(f"wrote {n} Gaussians of {pose.label} (SH degree {baked.sh_degree}) to {out}")
            elif fmt == "splat":
                n = write_splat(out, baked.gaussians, baked.sh_degree)
                print(f"wrote {n} Gaussians of {pose.label} (.splat, DC colour only) to {out}")
            else:
                faces = source.avatar.body.faces.cpu().numpy()
                write_mesh(out, body_out.vertices[0].cpu().numpy(), faces)
                print(f"wrote the body mesh of {pose.label} ({len(faces)} faces) to {out}")
    if "avatar" in formats:
        out = out_path("avatar", cfg, default_dir, "", name, several)
        save_avatar(out, source)
        print(f"wrote the avatar ({len(source.avatar.gaussians)} Gaussians, step {source.step}) to {out}")
