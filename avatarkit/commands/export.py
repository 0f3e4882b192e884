"""``avatarkit export run=DIR|FILE``: world-space splats of a pose, the posed mesh, the avatar file,
a skinned and animated glTF, a web player."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, ListConfig

from avatarkit import outputs
from avatarkit.cli import check_settings, refuse_added_keys, reports_errors
from avatarkit.errors import AvatarkitError
from avatarkit.export.mesh import MESH_FORMATS, write_mesh
from avatarkit.export.bake import bake
from avatarkit.export.ply import write_ply
from avatarkit.avatar.poses import select_pose, sequence
from avatarkit.avatar.source import open_source, save_avatar
from avatarkit.devices import resolve_device
from avatarkit.export.splat import write_splat
from avatarkit.atomic import write_bytes
from avatarkit.export.gltf import avatar_glb
from avatarkit.export.web import player_settings, write_web

FORMATS = ("ply", "splat", "mesh", "avatar", "gltf", "web")
#: Formats that hold one posed frame; gltf and web hold the canonical avatar and a motion.
POSED = ("ply", "splat", "mesh")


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
    suffix = {"ply": ".ply", "splat": ".splat", "mesh": f"_mesh.{cfg.mesh_format}", "avatar": ".avatar",
              "gltf": ".glb", "web": "_web"}[fmt]  # fmt: skip
    if cfg.out and not several:
        return Path(cfg.out)
    if cfg.out:
        out = Path(cfg.out)
        return out.with_name(out.stem + suffix)
    return default_dir / (avatar_name + ".avatar" if fmt == "avatar" else stem + suffix)


@hydra.main(version_base="1.3", config_path="pkg://avatarkit.conf", config_name="export")
@reports_errors
def main(cfg: DictConfig) -> None:
    refuse_added_keys(cfg, "export")
    check_settings(cfg, integers=("pose_index", "timestep"), numbers=("fps",), optional=("timestep",))
    formats = formats_of(cfg.format)
    if cfg.mesh_format not in MESH_FORMATS:
        raise AvatarkitError(f"mesh_format must be one of {list(MESH_FORMATS)}, got {cfg.mesh_format!r}")
    source = open_source(str(cfg.run), cfg.outputs, body_model_path=cfg.body_model_path,
                         device=resolve_device(cfg.device))  # fmt: skip
    # Names from inside the avatar's config are names, never paths.
    name = f"{plain_name(source.cfg.get('method_name'), 'avatar')}_{plain_name(source.cfg.get('subject'), 'subject')}"
    default_dir = source.out_dir("export")
    several = len(formats) > 1
    claim_targets(cfg, formats, default_dir, name, several)  # a file export did not write is refused now
    posed = [f for f in formats if f in POSED]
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
    if "gltf" in formats or "web" in formats:
        export_skinned(cfg, source, formats, default_dir, name, several)
    if "avatar" in formats:
        out = out_path("avatar", cfg, default_dir, "", name, several)
        save_avatar(out, source)
        print(f"wrote the avatar ({len(source.avatar.gaussians)} Gaussians, step {source.step}) to {out}")


def export_skinned(cfg: DictConfig, source, formats: list[str], default_dir: Path, name: str, several: bool) -> None:
    """``format=gltf`` (one .glb) and ``format=web`` (a player folder): the canonical avatar,
    its skin and the motion of ``pose_file`` or of the split (none with ``canonical=true``)."""
    if cfg.canonical:
        poses, notes, label = [], [], "canonical"
    else:
        poses, notes = sequence(source, cfg.split, cfg.pose_file)
        label = Path(cfg.pose_file).stem if cfg.pose_file else cfg.split
    glb = avatar_glb(source, poses, float(cfg.fps))
    for note in notes + glb.skin.notes:
        print(f"note: {note}")
    stem = f"{name}_{plain_name(label, 'motion')}"
    n, joints = len(glb.skin.gaussians.means), len(glb.skin.joint_names)
    if "gltf" in formats:
        out = out_path("gltf", cfg, default_dir, stem, name, several)
        write_bytes(out, glb.data)
        print(f"wrote {n} Gaussians skinned to {joints} joints, {len(poses)} frames of motion, to {out}")
    if "web" in formats:
        out = out_path("web", cfg, default_dir, stem, name, several)
        frames = source.frames(cfg.split) or source.frames("all")
        if not frames:
            raise AvatarkitError(f"format=web: {source.origin} has no cameras to start the player from")
        settings = player_settings(source, glb, frames[0], float(cfg.fps))
        modules = Path(cfg.web_modules) if cfg.web_modules else None
        write_web(out, glb.data, f"{stem}.glb", stem, settings, modules)
        where = f"a copy in {out}/modules" if modules else "the jsDelivr CDN"
        print(f"wrote the web player ({len(poses)} frames, JavaScript from {where}) to {out}; serve it with "
              f"'python -m http.server -d {out}' and open http://localhost:8000")  # fmt: skip


def claim_targets(cfg: DictConfig, formats: list[str], default_dir: Path, avatar_name: str, several: bool) -> None:
    """Claims every output file of this export before any work (:mod:`avatarkit.outputs`): a
    file ``out=`` names must be new or one an export wrote; files into the default folder are
    checked as they are written (the web player's folder is new or empty, as
    :func:`avatarkit.atomic.new_folder` makes it). The command's end releases the claims."""
    files = [out_path(f, cfg, default_dir, "", avatar_name, several) for f in formats if f != "web"] if cfg.out else []
    if not cfg.out and "avatar" in formats:
        files = [out_path("avatar", cfg, default_dir, "", avatar_name, several)]
    for folder in dict.fromkeys([default_dir, *(f.parent for f in files)]):
        outputs.claim(folder, "export", "out", [f for f in files if f.parent == folder], whole=False)
