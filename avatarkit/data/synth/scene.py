"""A posed synthetic SMPL body, the cameras that film it, and how its frames are stored.

Shared by the published layouts (``layouts.py``) and the raw capture (``capture.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from avatarkit.data.smpl_params import pelvis_joint, transform_smpl
from avatarkit.data.synth.cameras import Rig
from avatarkit.data.synth.mesh_raster import render_rgba
from avatarkit.data.synth.subject import SUPERSAMPLE, Posed, Texture, model_regions, pose_sequence, prepare_model, rig_and_texture
from avatarkit.errors import AvatarkitError

#: Photographed layouts have a real background; the synthetic one is this gray.
BACKDROP = (0.35, 0.4, 0.45)


@dataclass
class Scene:
    """A posed synthetic body and the cameras that film it.

    Attributes:
        posed: the sequence (smplx parameters per timestep, vertices).
        rig: intrinsics and world-to-camera of each camera (avatarkit conventions).
        texture: shades the body's fragments.
        model_path: the SMPL file the body was posed with.
        resolution: image width and height.
    """

    posed: Posed
    rig: Rig
    texture: Texture
    model_path: Path
    resolution: int

    @property
    def n_frames(self) -> int:
        return len(self.posed.vertices)

    @property
    def n_cameras(self) -> int:
        return len(self.rig.K)

    def params(self, t: int) -> dict[str, np.ndarray]:
        """smplx parameters of timestep ``t`` in the synthetic world."""
        return {k: np.asarray(v[t], np.float64) for k, v in self.posed.params.items()}

    def pelvis(self) -> np.ndarray:
        return pelvis_joint(self.model_path, self.posed.params["betas"][0])

    def rgba(self, t: int, c: int) -> np.ndarray:
        """The body at timestep ``t`` seen by camera ``c``, straight RGBA. [H, W, 4]"""
        res = self.resolution
        return render_rgba(self.posed.vertices[t], self.posed.faces, self.rig.K[c], self.rig.w2c[c], res, res,
                           self.texture, SUPERSAMPLE)  # fmt: skip


def make_scene(out: Path, seed: int, resolution: int, n_cameras: int, n_frames: int, variant: str) -> Scene:
    """Poses a synthetic SMPL body and puts its model file into ``out/body_model/``."""
    from avatarkit.body_models import build

    model_path = prepare_model(out / "body_model", "body", variant)
    model = build("smpl", model_path=str(model_path))
    posed = pose_sequence(model, "body", n_frames, seed)
    regions = model_regions(model_path, posed.canonical, "body")
    rig, texture = rig_and_texture("body", posed, regions, seed, resolution, n_cameras)
    return Scene(posed, rig, texture, model_path, resolution)


def composite(rgba: np.ndarray, background=BACKDROP) -> np.ndarray:
    """Straight RGBA over a solid background. [H, W, 4] -> [H, W, 3]"""
    a = rgba[..., 3:]
    return rgba[..., :3] * a + np.asarray(background, np.float32) * (1 - a)


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    """RGB in 0..1 as an 8-bit PNG."""
    path.parent.mkdir(parents=True, exist_ok=True)
    data = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)[..., ::-1]
    if not cv2.imwrite(str(path), data):
        raise AvatarkitError(f"{path}: could not be written")


def smpl_sequence_arrays(scene: Scene, to_world: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """``smpl_params.npz`` contents: betas [S] and per-frame pose and translation."""
    params = [scene.params(t) for t in range(scene.n_frames)]
    if to_world is not None:
        pelvis = scene.pelvis()
        params = [transform_smpl(p, to_world, pelvis) for p in params]
    return {"betas": np.asarray(params[0]["betas"], np.float32),
            **{k: np.stack([p[k] for p in params]).astype(np.float32) for k in ("global_orient", "body_pose", "transl")}}  # fmt: skip
