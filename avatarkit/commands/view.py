"""``avatarkit view run=DIR|FILE``: a web viewer that plays and poses the avatar (viser)."""

from __future__ import annotations

import time
from pathlib import Path

import hydra
from omegaconf import DictConfig

from avatarkit.cli import check_settings, refuse_added_keys, reports_errors
from avatarkit.errors import AvatarkitError
from avatarkit.export.ply import read_ply
from avatarkit.avatar.poses import sequence
from avatarkit.avatar.source import open_source
from avatarkit.devices import resolve_device
from avatarkit.rasterizers import RASTERIZERS


@hydra.main(version_base="1.3", config_path="pkg://avatarkit.conf", config_name="view")
@reports_errors
def main(cfg: DictConfig) -> None:
    refuse_added_keys(cfg, "view")
    check_settings(cfg, integers=("port", "max_size", "expressions", "camera"), numbers=("fps",), optional=("camera",))
    try:
        from avatarkit.viewer.server import AvatarViewer, ViewerSettings
    except ImportError as exc:  # viser is an optional extra
        raise AvatarkitError(f"avatarkit view needs viser ({exc}); install it with pip install 'avatarkit[viewer]'") from exc

    settings = ViewerSettings(host=str(cfg.host), port=int(cfg.port), fps=float(cfg.fps), max_size=int(cfg.max_size),
                              expressions=int(cfg.expressions),
                              camera=None if cfg.camera is None else int(cfg.camera))  # fmt: skip
    if not 0 < settings.port < 65536:
        raise AvatarkitError(f"port must be 1..65535, got {settings.port}")
    if str(cfg.run).endswith(".ply"):
        gs, degree = read_ply(Path(str(cfg.run)))
        backend = RASTERIZERS.build({"name": cfg.backend or "auto"})
        viewer = AvatarViewer(None, [], settings, static=(gs, degree), static_rasterizer=backend)
        what = f"{cfg.run} ({len(gs.means)} Gaussians, static)"
    else:
        source = open_source(str(cfg.run), cfg.outputs, cfg.backend, cfg.body_model_path, resolve_device(cfg.device))
        poses, notes = sequence(source, cfg.split, cfg.pose_file)
        for note in notes:
            print(f"note: {note}")
        viewer = AvatarViewer(source, poses, settings)
        what = f"{source.origin} ({len(poses)} frames of {Path(cfg.pose_file).name if cfg.pose_file else cfg.split})"
    print(f"avatarkit view: {what}")
    print(f"avatarkit view: open {viewer.url}  (Ctrl+C stops)", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
