"""Calibrating a static multi-view rig with pycolmap, on CPU, and fixing its gauge.

One picture per camera goes through SIFT feature extraction, exhaustive matching and
incremental mapping. Structure from motion recovers the cameras only up to a
similarity; :func:`normalise` then fixes it by a rule that needs no markers:

- **up** is the mean of the cameras' image-up directions (``-y`` of each OpenCV
  camera): cameras of a capture rig stand upright, so their tilts cancel out;
- **origin** is the point nearest to every camera's optical axis, the point the rig
  looks at;
- **scale** makes the cameras' mean distance from that point ``rig_radius`` metres;
- **heading**: world ``+z`` points from the origin towards the first camera (by name),
  horizontally, so a subject facing that camera faces ``+z`` like the body models.

World axes: ``+y`` up, ``+z`` towards the first camera, ``+x = y × z``.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from avatarkit.data.colmap import pinhole_and_distortion
from avatarkit.errors import AvatarkitError

#: Fewer SIFT features than this usually means too little texture or a blurred picture.
FEW_FEATURES = 100


@dataclass(frozen=True)
class Calibrated:
    """One camera as calibrated.

    Attributes:
        K: intrinsics, pixel centres at +0.5 (COLMAP's and avatarkit's convention). [3, 3]
        dist: OpenCV distortion coefficients. [N]
        w2c: OpenCV world-to-camera. [4, 4]
        width: image width.
        height: image height.
    """

    K: np.ndarray
    dist: np.ndarray
    w2c: np.ndarray
    width: int
    height: int


@dataclass
class CalibrationSettings:
    """Args:
    camera_model: the COLMAP camera model fitted (``SIMPLE_PINHOLE``, ``PINHOLE``,
        ``SIMPLE_RADIAL``, ``RADIAL``, ``OPENCV``, ``FULL_OPENCV``).
    single_camera: one set of intrinsics for every camera (identical cameras and lenses).
    focal_factor: initial focal length as a multiple of the larger image side.
    min_registered: cameras that must register (None: all).
    rig_radius: metres between the cameras and the point they look at, on average.
    threads: CPU threads for pycolmap (-1: all).
    """

    camera_model: str = "SIMPLE_RADIAL"
    single_camera: bool = False
    focal_factor: float = 1.2
    min_registered: int | None = None
    rig_radius: float = 1.0
    threads: int = -1


def run_sfm(pictures: dict[str, np.ndarray], work: Path, settings: CalibrationSettings, progress) -> dict[str, Calibrated]:
    """Calibrates the cameras that took ``pictures`` (one each) and normalises the result.

    Args:
        pictures: one BGR picture per camera name, taken at the same moment.
        work: scratch folder (created, and removed on success).
        settings: calibration settings.
        progress: a tqdm-like bar with ``update`` and ``set_postfix_str`` (3 steps).

    Returns:
        The calibrated cameras by name, in the normalised world.
    """
    import pycolmap

    if len(pictures) < 2:
        raise AvatarkitError(f"calibration needs at least 2 cameras, got {len(pictures)} ({sorted(pictures)}); "
                             "give a calibration with 'cameras=' for a monocular capture")  # fmt: skip
    if settings.camera_model not in ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"):
        raise AvatarkitError(f"camera_model '{settings.camera_model}': expected a pinhole or OpenCV-style COLMAP model")
    images = work / "images"
    if work.exists():
        shutil.rmtree(work)
    images.mkdir(parents=True)
    for name, picture in pictures.items():
        cv2.imwrite(str(images / f"{name}.png"), picture)
    db = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = settings.camera_model
    reader.default_focal_length_factor = float(settings.focal_factor)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = settings.threads
    mode = pycolmap.CameraMode.SINGLE if settings.single_camera else pycolmap.CameraMode.PER_IMAGE
    progress.set_postfix_str("SIFT features")
    pycolmap.extract_features(db, images, camera_mode=mode, reader_options=reader, extraction_options=extraction,
                              device=pycolmap.Device.cpu)  # fmt: skip
    progress.update(1)
    progress.set_postfix_str("exhaustive matching")
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = settings.threads
    pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    progress.update(1)
    progress.set_postfix_str("incremental mapping")
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = settings.threads
    options.random_seed = 0
    models = pycolmap.incremental_mapping(db, images, work / "sparse", options=options)
    progress.update(1)
    best = max(models.values(), key=lambda r: r.num_reg_images(), default=None)
    registered = {im.name[:-4]: im for im in best.images.values() if im.has_pose} if best is not None else {}
    needed = len(pictures) if settings.min_registered is None else int(settings.min_registered)
    if len(registered) < needed:
        reasons = diagnose(db, sorted(set(pictures) - set(registered)), models, best)
        raise AvatarkitError(
            f"calibration registered {len(registered)} of {len(pictures)} cameras (needs {needed}); "
            f"unregistered: {'; '.join(reasons)}"
        )
    cameras = {}
    for name, image in registered.items():
        cam = best.cameras[image.camera_id]
        f, dist = pinhole_and_distortion(cam.model_name, np.asarray(cam.params), f"calibrated camera {name}")
        K = np.array([[f[0], 0, f[2]], [0, f[1], f[3]], [0, 0, 1]])
        w2c = np.eye(4)
        w2c[:3] = np.asarray(image.cam_from_world().matrix())
        cameras[name] = Calibrated(K, dist, w2c, int(cam.width), int(cam.height))
    shutil.rmtree(work, ignore_errors=True)
    return normalise(cameras, settings.rig_radius)


def diagnose(db_path: Path, names: list[str], models: dict, best) -> list[str]:
    """Why each of ``names`` did not register, from the feature database and the models.

    Returns:
        ``"<name>: <reason>"`` per camera.
    """
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        ids = {im.name[:-4]: im.image_id for im in db.read_all_images()}
        by_id = {v: k for k, v in ids.items()}
        pair_ids, geometries = db.read_two_view_geometries()
        verified: dict[str, list[tuple[int, str]]] = {n: [] for n in ids}
        for pair, geometry in zip(pair_ids, geometries):
            a, b = pycolmap.pair_id_to_image_pair(pair)
            count = len(geometry.inlier_matches)
            verified[by_id[a]].append((count, by_id[b]))
            verified[by_id[b]].append((count, by_id[a]))
        others = [m for m in models.values() if m is not best]
        out = []
        for name in names:
            if name not in ids:
                out.append(f"{name}.png: not read by the feature extractor")
                continue
            features = db.num_keypoints_for_image(ids[name])
            pairs = sorted(verified[name], reverse=True)
            elsewhere = [m for m in others if any(im.name[:-4] == name for im in m.images.values())]
            if features < FEW_FEATURES:
                why = f"only {features} SIFT features (too little texture, blur or a dark picture)"
            elif not pairs:
                why = f"{features} SIFT features but no geometrically verified matches with any camera (no overlap)"
            elif pairs[0][0] < 15:
                why = f"at most {pairs[0][0]} verified matches (with {pairs[0][1]}); the mapper needs 15"
            elif elsewhere:
                why = f"registered only in a separate model of {elsewhere[0].num_reg_images()} cameras, not connected to the main one"
            else:
                shown = ", ".join(f"{n} ({c})" for c, n in pairs[:3])
                why = f"the mapper could not place it from its verified matches: {shown}"
            out.append(f"{name}.png: {why}")
        return out
    finally:
        db.close()


def normalise(cameras: dict[str, Calibrated], rig_radius: float) -> dict[str, Calibrated]:
    """Fixes the similarity gauge of a calibration by the rule in this module's docstring."""
    if not rig_radius > 0:
        raise AvatarkitError(f"rig_radius must be a positive number of metres, got {rig_radius!r}")
    names = sorted(cameras)
    R = np.stack([cameras[n].w2c[:3, :3] for n in names])  # [C, 3, 3]
    t = np.stack([cameras[n].w2c[:3, 3] for n in names])  # [C, 3]
    centres = -np.einsum("cji,cj->ci", R, t)  # [C, 3] = -R^T t
    up = -R[:, 1, :].mean(0)  # image-up (-y) of each camera, in world coordinates
    if np.linalg.norm(up) < 1e-6:
        raise AvatarkitError("calibration: the cameras' up directions cancel out; the rule needs upright cameras")
    up /= np.linalg.norm(up)
    axes = R[:, 2, :]  # [C, 3] optical axes
    # The point nearest every optical axis: sum_i (I - d d^T)(o - c_i) = 0.
    P = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]  # [C, 3, 3]
    A, b = P.sum(0), np.einsum("cij,cj->i", P, centres)
    if np.linalg.cond(A) > 1e8:
        raise AvatarkitError("calibration: the cameras' optical axes are parallel; no point they all look at")
    origin = np.linalg.solve(A, b)
    scale = rig_radius / np.linalg.norm(centres - origin, axis=1).mean()
    forward = centres[0] - origin
    forward -= up * (forward @ up)
    if np.linalg.norm(forward) < 1e-9:
        raise AvatarkitError(f"calibration: camera {names[0]} sits on the up axis through the origin; no heading")
    z = forward / np.linalg.norm(forward)
    x = np.cross(up, z)
    W = np.stack([x, up, z])  # rows: new axes in old world coordinates
    out = {}
    for i, name in enumerate(names):
        cam = cameras[name]
        w2c = np.eye(4)
        w2c[:3, :3] = R[i] @ W.T
        w2c[:3, 3] = scale * (R[i] @ origin + t[i])
        out[name] = Calibrated(cam.K, cam.dist, w2c, cam.width, cam.height)
    return out
