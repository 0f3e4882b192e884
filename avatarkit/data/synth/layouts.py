"""A synthetic body written in the published layouts, so every loader runs end to end.

``write_layout(out, "zjumocap", ...)`` renders a synthetic SMPL subject and stores it
the way the dataset's own preprocessing does: ``peoplesnapshot`` (InstantAvatar: one
camera, SMPL in camera coordinates), ``zjumocap`` (``annots.npy`` in millimetres, a
z-up world, Rh/Th parameters, lens distortion applied to the images), ``colmap`` (a
COLMAP model and ``smpl_params.npz``) and ``capture`` (raw per-camera frames in a
textured room plus background plates, the input of ``avatarkit preprocess``). The body
model file goes to ``<out>/body_model/`` as for every synthetic subject.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from avatarkit.data.captured import avatarkit_to_opencv_K
from avatarkit.data.colmap import write_model
from avatarkit.data.images import write_mask
from avatarkit.safe_io.npyfiles import save_pickled_npy
from avatarkit.data.peoplesnapshot import default_splits
from avatarkit.data.smpl_params import smplx_to_zju, transform_smpl
from avatarkit.data.synth.capture import write_capture
from avatarkit.data.synth.scene import Scene, composite, make_scene, smpl_sequence_arrays, write_rgb
from avatarkit.data.synth.subject import DEFAULT_FRAMES, make_subject
from avatarkit.errors import AvatarkitError

LAYOUTS = ("nersemble", "peoplesnapshot", "zjumocap", "colmap", "capture")
#: ZJU-MoCap's world is z-up; the synthetic one y-up. x -> x, y -> z, z -> -y.
Y_UP_TO_Z_UP = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], np.float64)
#: Radial distortion written into the synthetic ZJU-MoCap cameras (k1, k2, p1, p2, k3).
ZJU_DISTORTION = np.array([-0.06, 0.02, 0.0, 0.0, 0.0])


def distort(image: np.ndarray, K_cv: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """What a lens with ``dist`` records of a scene whose pinhole image is ``image``.

    Each output pixel looks up the pinhole image where its undistorted position falls.

    Args:
        image: pinhole image. [H, W, C]
        K_cv: intrinsics, OpenCV pixel convention. [3, 3]
        dist: OpenCV distortion coefficients. [N]
    """
    h, w = image.shape[:2]
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    points = np.stack([jj, ii], -1).reshape(-1, 1, 2)  # [HW, 1, 2]
    undist = cv2.undistortPoints(points, K_cv, dist, P=K_cv).reshape(h, w, 2).astype(np.float32)
    return cv2.remap(np.ascontiguousarray(image, np.float32), undist[..., 0], undist[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0).reshape(image.shape)  # fmt: skip


def write_peoplesnapshot(out: Path, scene: Scene, camera: int = 0) -> Path:
    """InstantAvatar's layout from one camera; SMPL moved into that camera's frame (extrinsic = identity)."""
    K_cv = avatarkit_to_opencv_K(scene.rig.K[camera])
    res = scene.resolution
    np.savez(out / "cameras.npz", intrinsic=K_cv, extrinsic=np.eye(4), height=res, width=res)
    pelvis = scene.pelvis()
    cam = [transform_smpl(scene.params(t), scene.rig.w2c[camera], pelvis) for t in range(scene.n_frames)]
    stacked = {k: np.stack([p[k] for p in cam]) for k in cam[0]}
    thetas = np.concatenate([stacked["global_orient"], stacked["body_pose"]], -1)  # [T, 72]
    np.savez(out / "poses.npz", betas=stacked["betas"][0], thetas=thetas, transl=stacked["transl"])
    (out / "poses").mkdir(parents=True, exist_ok=True)
    for split, spec in default_splits(scene.n_frames).items():
        idx = list(range(scene.n_frames))[slice(*spec)]
        if idx:
            np.savez(out / "poses" / f"anim_nerf_{split}.npz", betas=stacked["betas"][:1],
                     **{k: stacked[k][idx] for k in ("global_orient", "body_pose", "transl")})  # fmt: skip
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    for t in range(scene.n_frames):
        rgba = scene.rgba(t, camera)
        write_rgb(out / "images" / f"image_{t:04d}.png", composite(rgba))
        np.save(out / "masks" / f"mask_{t:04d}.npy", (rgba[..., 3] > 0.5).astype(np.uint8))
    return out


def write_zjumocap(out: Path, scene: Scene) -> Path:
    """ZJU-MoCap's layout: z-up world, millimetres, Rh/Th fits and distorted images."""
    to_world = Y_UP_TO_Z_UP
    cams = {"K": [], "R": [], "T": [], "D": []}
    for c in range(scene.n_cameras):
        w2c = scene.rig.w2c[c] @ np.linalg.inv(to_world)
        cams["K"].append(avatarkit_to_opencv_K(scene.rig.K[c]))
        cams["R"].append(w2c[:3, :3])
        cams["T"].append(w2c[:3, 3:4] * 1000.0)
        cams["D"].append(ZJU_DISTORTION.reshape(5, 1).copy())
    ims = [{"ims": [f"images/{c:02d}/{t:06d}.png" for c in range(scene.n_cameras)]} for t in range(scene.n_frames)]
    save_pickled_npy(out / "annots.npy", {"cams": cams, "ims": ims})
    pelvis = scene.pelvis()
    for t in range(scene.n_frames):
        zju = smplx_to_zju(transform_smpl(scene.params(t), to_world, pelvis), pelvis)
        save_pickled_npy(out / "smpl_params" / f"{t}.npy", zju)
        for c in range(scene.n_cameras):
            rgba = scene.rgba(t, c)
            premult = np.concatenate([rgba[..., :3] * rgba[..., 3:], rgba[..., 3:]], -1)
            warped = distort(premult, cams["K"][c], ZJU_DISTORTION)
            write_rgb(out / ims[t]["ims"][c], warped[..., :3])  # premultiplied: on black, as ZJU's dark room
            write_mask(out / "mask" / f"{c:02d}" / f"{t:06d}.png", (warped[..., 3] > 0.5).astype(np.float32))
    return out


def write_colmap(out: Path, scene: Scene) -> Path:
    """avatarkit's ``colmap`` layout with the known cameras as the COLMAP model."""
    names = [f"cam{c:02d}" for c in range(scene.n_cameras)]
    write_model(out / "sparse" / "0", names, scene.rig.K, scene.rig.w2c, scene.resolution, scene.resolution)
    np.savez(out / "smpl_params.npz", **smpl_sequence_arrays(scene))
    for t in range(scene.n_frames):
        for c, name in enumerate(names):
            rgba = scene.rgba(t, c)
            write_rgb(out / "images" / name / f"{t:06d}.png", composite(rgba))
            write_mask(out / "masks" / name / f"{t:06d}.png", rgba[..., 3])
    return out


def write_layout(
    out: str | Path,
    layout: str = "zjumocap",
    seed: int = 0,
    resolution: int = 128,
    n_cameras: int | None = None,
    n_frames: int | None = None,
    variant: str = "default",
) -> Path:
    """Writes a synthetic SMPL subject in ``layout`` into ``out``.

    Args:
        out: target folder (created; files are overwritten).
        layout: one of :data:`LAYOUTS`.
        seed: shape, motion and appearance.
        resolution: image width and height.
        n_cameras: cameras (``peoplesnapshot`` uses the first only; default 12).
        n_frames: timesteps (default 32).
        variant: "default" or "procedural" body model.
    """
    if layout not in LAYOUTS:
        raise AvatarkitError(f"synth layout '{layout}': expected one of {list(LAYOUTS)}")
    if layout == "nersemble":
        return make_subject(out, "body", seed, resolution, n_cameras, n_frames, variant)
    n_cameras = 12 if n_cameras is None else int(n_cameras)
    n_frames = DEFAULT_FRAMES if n_frames is None else int(n_frames)
    if n_cameras < 1 or n_frames < 1 or resolution < 8:
        raise AvatarkitError(f"synth: n_cameras={n_cameras}, n_frames={n_frames}, resolution={resolution}; expected ≥1, ≥1, ≥8")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scene = make_scene(out, seed, resolution, n_cameras, n_frames, variant)
    if layout == "capture":
        write_capture(out, scene, seed)
    else:
        {"peoplesnapshot": write_peoplesnapshot, "zjumocap": write_zjumocap, "colmap": write_colmap}[layout](out, scene)
    (out / "synth_layout.json").write_text(json.dumps({"layout": layout, "seed": seed, "resolution": resolution,
                                                       "n_cameras": n_cameras, "n_frames": n_frames,
                                                       "variant": variant}, indent=1))  # fmt: skip
    return out
