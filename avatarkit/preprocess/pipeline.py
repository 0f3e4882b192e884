"""``avatarkit preprocess``: raw footage in, avatarkit's ``colmap`` layout out.

Stages, each with a progress bar:

1. **cameras**: calibrate the rig with pycolmap (:mod:`avatarkit.preprocess.calibrate`)
   on one picture per camera, or read a given calibration;
2. **frames**: read every ``every``-th frame of each camera's video or image folder,
   undistort it with its camera's lens model, resize it, and write it with its mask,
   taken from the user's masks or from background subtraction against a plate;
3. **write**: the pinhole COLMAP model of the undistorted, resized frames and a report.

Everything is written into a temporary sibling of ``out`` that is renamed into place
at the end, so a failing stage leaves nothing behind. ``overwrite=true`` on an earlier
capture replaces only the files its manifest lists (:mod:`avatarkit.outputs`); files the
user added (``smpl_params.npz``) stay. The body fit
(``smpl_params.npz``) comes from the user's own tracker, in the world written here.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
from tqdm import tqdm

from avatarkit import outputs
from avatarkit.checks import check_range
from avatarkit.data.base import check_rotation
from avatarkit.data.captured import avatarkit_to_opencv_K
from avatarkit.data.colmap import read_model, write_model
from avatarkit.errors import AvatarkitError
from avatarkit.preprocess.calibrate import Calibrated, CalibrationSettings, run_sfm
from avatarkit.preprocess.masks import PlateSubtractor
from avatarkit.preprocess.sources import Source, discover, plate_source, read_picture, read_plate


@dataclass
class PreprocessSettings:
    """Settings of ``avatarkit preprocess`` (conf/preprocess.yaml documents each).

    Attributes:
        input: per-camera videos or image folders (or one video / one folder: monocular).
        out: the capture folder to write (the ``colmap`` layout).
        masks: user masks, named and laid out like ``input``.
        background: background plates, ``<camera>.<png|jpg|mp4...>`` or ``<camera>/``.
        cameras: a known calibration: a COLMAP model folder, or an ``.npz`` with ``names``,
            ``K`` (pixel centres at +0.5), ``w2c`` and optionally ``dist`` (OpenCV order).
        calibration_images: one picture per camera to calibrate on (``<camera>.png``);
            None: frame ``calibration_frame`` of each camera.
        calibration_frame: the frame calibrated on when no ``calibration_images``.
        camera_model: COLMAP camera model fitted per camera.
        single_camera: one set of intrinsics for every camera.
        focal_factor: initial focal length / larger image side.
        min_registered: cameras that must register (None: all).
        rig_radius: metres from the cameras to the point they look at (fixes the scale).
        every: keep every n-th frame.
        max_frames: at most this many frames per camera (None: all).
        resize: scale factor applied to the frames after undistortion.
        mask_threshold: background subtraction's squared Mahalanobis threshold (MOG2).
        overwrite: replace an existing ``out``.
        verbose: show pycolmap's log.
    """

    input: str = ""
    out: str = ""
    masks: Optional[str] = None
    background: Optional[str] = None
    cameras: Optional[str] = None
    calibration_images: Optional[str] = None
    calibration_frame: int = 0
    camera_model: str = "SIMPLE_RADIAL"
    single_camera: bool = False
    focal_factor: float = 1.2
    min_registered: Optional[int] = None
    rig_radius: float = 1.0
    every: int = 1
    max_frames: Optional[int] = None
    resize: float = 1.0
    mask_threshold: float = 16.0
    overwrite: bool = False
    verbose: bool = False


def _check(s: PreprocessSettings) -> None:
    def integer(name: str, low: int, optional: bool = False) -> None:
        check_range(name, getattr(s, name), low, integer=True, optional=optional)

    def number(name: str, low: float, high: float) -> None:
        check_range(name, getattr(s, name), low, high, open_low=True)

    for key in ("input", "out"):
        if not getattr(s, key):
            raise AvatarkitError(f"{key}= is required")
    integer("every", 1)
    integer("max_frames", 1, optional=True)
    integer("calibration_frame", 0)
    integer("min_registered", 2, optional=True)
    number("resize", 0.0, 8.0)
    number("rig_radius", 0.0, 1e6)
    number("focal_factor", 0.0, 100.0)
    number("mask_threshold", 0.0, 1e6)
    if s.masks and s.background:
        raise AvatarkitError("give masks= or background=, not both")


def preprocess(settings: PreprocessSettings) -> Path:
    """Runs every stage and returns the written capture folder."""
    _check(settings)
    out = Path(settings.out).expanduser()
    _check_out(out, settings)
    sources = discover(Path(settings.input), "input")
    names = [s.name for s in sources]
    mask_sources = _mask_sources(settings, names)
    plates = _plates(settings, names)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        import pycolmap

        pycolmap.logging.minloglevel = 0 if settings.verbose else 2
        cameras, calibration = _cameras(settings, sources, tmp / "work")
        sizes, frames = _write_frames(settings, sources, cameras, mask_sources, plates, tmp)
        with tqdm(total=1, desc="write", dynamic_ncols=True) as bar:
            written = [n for n in names if n in sizes]  # cameras that calibrated (min_registered may spare some)
            K = np.stack([sizes[n][2] for n in written])
            w2c = np.stack([cameras[n].w2c for n in written])
            write_model(tmp / "sparse" / "0", written, K, w2c, [sizes[n][0] for n in written],
                        [sizes[n][1] for n in written], image_names=[f"{n}/{0:06d}.png" for n in written])  # fmt: skip
            report = {"settings": asdict(settings), "cameras": written, "frames": frames,
                      "masks": "user" if mask_sources else ("background subtraction" if plates else "none"),
                      "calibration": calibration}  # fmt: skip
            (tmp / REPORT).write_text(json.dumps(report, indent=1, default=str))
            shutil.rmtree(tmp / "work", ignore_errors=True)
            _replace(out, tmp)
            bar.update(1)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out


#: The report every capture this command writes holds.
REPORT = "preprocess.json"


#: What a capture holds at its top level; an unlisted file below these would be replaced.
WRITES = ("images", "masks", "sparse", REPORT)
PURPOSE = "preprocess"


def _check_out(out: Path, settings: PreprocessSettings) -> None:
    """``out`` must be new or empty, or a capture this command wrote (with ``overwrite=true``),
    and apart from every input: equal to, inside or above one, replacing it would delete it."""
    target = out.resolve()
    for key in ("input", "masks", "background", "cameras", "calibration_images"):
        value = getattr(settings, key)
        if not value:
            continue
        source = Path(value).expanduser().resolve()
        if target == source or target in source.parents or source in target.parents:
            how = "is" if target == source else "lies above" if target in source.parents else "lies inside"
            raise AvatarkitError(f"out={out} {how} {key}={value}; write the capture to a folder apart from the inputs")
    if out.is_symlink():
        raise AvatarkitError(f"out={out}: is a symbolic link (to {os.path.realpath(out)}); preprocess writes only "
                             "into a real folder: give the folder itself or a new one")  # fmt: skip
    if not out.exists():
        return
    if not out.is_dir():
        raise AvatarkitError(f"out={out}: exists and is not a folder")
    if not any(out.iterdir()):
        return
    if not settings.overwrite:
        raise AvatarkitError(f"out={out}: exists and is not empty; add overwrite=true to replace a capture written before")
    manifest = outputs.Manifest.read(out)
    if PURPOSE not in manifest.folders:
        had = f"holds {REPORT} but no {outputs.MANIFEST} list of the files preprocess wrote" if (out / REPORT).is_file() \
            else f"is not a capture avatarkit wrote (no {REPORT}, no {outputs.MANIFEST})"
        raise AvatarkitError(f"out={out}: {had}, so overwrite=true cannot tell its files from yours and leaves it "
                             "alone; give a new folder")  # fmt: skip
    owned = {k for k, by in manifest.files.items() if by == PURPOSE}
    for top in WRITES:
        for path in [out / top] + (sorted((out / top).rglob("*")) if (out / top).is_dir() else []):
            rel = path.relative_to(out).as_posix()
            if os.path.lexists(path) and not path.is_dir() and rel not in owned:
                raise AvatarkitError(f"{path}: was not written by avatarkit preprocess (its capture's "
                                     f"{outputs.MANIFEST} does not list it) and overwrite=true would replace it; "
                                     "move it out of the capture first")  # fmt: skip


def _files(folder: Path) -> list[str]:
    """Every file below ``folder``, relative, in POSIX spelling."""
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if not p.is_dir())


def _replace(out: Path, tmp: Path) -> None:
    """Puts the finished capture ``tmp`` at ``out``: renamed into place when ``out`` is new or
    empty; over an earlier capture, its listed files are replaced one by one and every other
    file (the user's ``smpl_params.npz``, notes) stays."""
    new = _files(tmp)
    if not out.exists() or not any(out.iterdir()):
        outputs.write_manifest(tmp, PURPOSE, {f: PURPOSE for f in new})
        if out.exists():
            out.rmdir()
        os.rename(tmp, out)
        return
    owned = {k for k, by in outputs.Manifest.read(out).files.items() if by == PURPOSE}
    for rel in new:
        if os.path.lexists(out / rel) and rel not in owned:
            raise AvatarkitError(f"{out / rel}: was not written by avatarkit preprocess and the new capture holds a "
                                 "file of that name; nothing was replaced: move it out of the capture")  # fmt: skip
    outputs.write_manifest(out, PURPOSE, {f: PURPOSE for f in owned | set(new)})  # a kill leaves every file listed
    for rel in sorted(owned - set(new)):
        path = out / rel
        if os.path.lexists(path) and not path.is_dir():
            path.unlink()
        _prune(path.parent, out)
    for rel in new:
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp / rel, out / rel)
    outputs.write_manifest(out, PURPOSE, {f: PURPOSE for f in new})


def _prune(folder: Path, top: Path) -> None:
    """Removes ``folder`` and its parents below ``top`` while they are empty."""
    while folder != top and top in folder.parents:
        try:
            folder.rmdir()
        except OSError:
            return
        folder = folder.parent


def _mask_sources(settings: PreprocessSettings, names: list[str]) -> dict[str, Source]:
    if not settings.masks:
        return {}
    found = {s.name: s for s in discover(Path(settings.masks), "masks")}
    missing = sorted(set(names) - set(found))
    if missing:
        raise AvatarkitError(f"masks: {settings.masks} has no masks for camera(s) {missing}")
    return found


def _plates(settings: PreprocessSettings, names: list[str]) -> dict[str, Source]:
    if not settings.background:
        return {}
    root = Path(settings.background).expanduser()
    if not root.is_dir():
        raise AvatarkitError(f"background: {root} is not a folder of plates (<camera>.png or <camera>/)")
    plates = {n: plate_source(root, n) for n in names}
    missing = sorted(n for n, p in plates.items() if p is None)
    if missing:
        raise AvatarkitError(f"background: {root} has no plate for camera(s) {missing} (expected <camera>.png, a video or a folder)")
    return plates  # type: ignore[return-value]


def _frame_indices(settings: PreprocessSettings, source: Source) -> list[int]:
    indices = list(range(0, source.count(), settings.every))
    return indices[: settings.max_frames] if settings.max_frames else indices


def _cameras(settings: PreprocessSettings, sources: list[Source], work: Path) -> tuple[dict[str, Calibrated], dict]:
    """The calibration of every camera (given or computed), and what the report says of it."""
    names = [s.name for s in sources]
    if settings.cameras:
        with tqdm(total=1, desc="cameras", dynamic_ncols=True) as bar:
            cameras = _read_calibration(Path(settings.cameras).expanduser())
            bar.update(1)
        missing = sorted(set(names) - set(cameras))
        if missing:
            raise AvatarkitError(f"cameras: {settings.cameras} has no camera named {missing} (it has {sorted(cameras)})")
        return {n: cameras[n] for n in names}, {"source": str(settings.cameras)}
    if len(sources) < 2:
        raise AvatarkitError(f"input: {settings.input} is a monocular capture; give its calibration with cameras=")
    pictures = {}
    for source in sources:
        if settings.calibration_images:
            found = plate_source(Path(settings.calibration_images).expanduser(), source.name)
            if found is None:
                raise AvatarkitError(f"calibration_images: no picture of camera {source.name} in {settings.calibration_images}")
            pictures[source.name] = read_plate(found)[0]
        else:
            picture = next((p for _, p in source.read([settings.calibration_frame])), None)
            if picture is None:
                raise AvatarkitError(f"{source.path}: has no frame {settings.calibration_frame} to calibrate on (calibration_frame)")
            pictures[source.name] = picture
    calib = CalibrationSettings(settings.camera_model, settings.single_camera, settings.focal_factor,
                                settings.min_registered, settings.rig_radius)  # fmt: skip
    with tqdm(total=3, desc="calibrate", dynamic_ncols=True) as bar:
        cameras = run_sfm(pictures, work, calib, bar)
    missing = sorted(set(names) - set(cameras))
    if missing:  # min_registered allowed some to fail; their frames cannot be used
        tqdm.write(f"calibration: camera(s) {missing} did not register and are left out")
    return cameras, {"source": "pycolmap", "registered": sorted(cameras), "rule": "up: mean camera up; origin: nearest "
                     "point to the optical axes; scale: rig_radius; +z towards the first camera",
                     "rig_radius": settings.rig_radius}  # fmt: skip


def _read_calibration(path: Path) -> dict[str, Calibrated]:
    """A known calibration: a COLMAP model folder or an ``.npz`` (names, K, w2c, dist, width, height)."""
    if path.is_dir():
        return {n: Calibrated(c.K, c.dist, c.w2c, c.width, c.height) for n, c in read_model(path).items()}
    from avatarkit.safe_io.npyfiles import load_npz

    data = load_npz(path)
    missing = [k for k in ("names", "K", "w2c") if k not in data]
    if missing:
        raise AvatarkitError(f"{path}: key(s) {missing} missing; a calibration npz holds names, K, w2c[, dist, width, height]")
    names = [str(n) for n in data["names"]]
    K, w2c = np.asarray(data["K"], np.float64), np.asarray(data["w2c"], np.float64)
    if K.shape != (len(names), 3, 3) or w2c.shape != (len(names), 4, 4):
        n = len(names)
        raise AvatarkitError(f"{path}: K must be [{n}, 3, 3] and w2c [{n}, 4, 4], got {list(K.shape)}, {list(w2c.shape)}")
    if not (np.isfinite(K).all() and np.isfinite(w2c).all()):
        raise AvatarkitError(f"{path}: 'K' and 'w2c' must be finite")
    for i, name in enumerate(names):
        check_rotation(w2c[i, :3, :3], f"{path} camera '{name}'", "w2c")
    dist = np.asarray(data["dist"], np.float64) if "dist" in data else np.zeros((len(names), 4))
    sizes = _calibration_sizes(data, path, len(names))
    return {n: Calibrated(K[i], dist[i], w2c[i], *sizes[i]) for i, n in enumerate(names)}


def _calibration_sizes(data: dict[str, np.ndarray], path: Path, n: int) -> list[tuple[int, int]]:
    """Per-camera (width, height) of a calibration npz; (0, 0) each when it lists none."""
    if "width" not in data and "height" not in data:
        return [(0, 0)] * n
    for key in ("width", "height"):
        value = data.get(key)
        if value is None or value.dtype.kind not in "iu" or value.shape != (n,) or (value <= 0).any():
            found = "missing" if value is None else f"{value.dtype} {list(value.shape)}"
            raise AvatarkitError(f"{path}: '{key}' must be [{n}] positive integers (one per camera), found {found}")
    return [(int(w), int(h)) for w, h in zip(data["width"], data["height"])]


def _write_frames(settings, sources, cameras, mask_sources, plates, tmp: Path) -> tuple[dict, int]:
    """Undistorts, resizes and writes every kept frame and its mask; returns sizes and the frame count."""
    kept = {s.name: _frame_indices(settings, s) for s in sources if s.name in cameras}
    total = sum(len(v) for v in kept.values())
    sizes: dict[str, tuple[int, int, np.ndarray]] = {}
    counts: dict[str, int] = {}
    with tqdm(total=total, desc="frames", dynamic_ncols=True) as bar:
        for source in sources:
            if source.name not in cameras:
                continue
            cam = cameras[source.name]
            prepare = None
            subtract = None
            masks = mask_sources[source.name].read(kept[source.name]) if mask_sources else None
            n = 0
            for n, (index, picture) in enumerate(source.read(kept[source.name]), start=1):
                if prepare is None:
                    prepare, size = _preparer(settings, cam, picture, source)
                    sizes[source.name] = size
                    if plates:
                        subtract = PlateSubtractor([prepare(p) for p in read_plate(plates[source.name])], settings.mask_threshold)
                image = prepare(picture)
                name = f"{n - 1:06d}.png"
                _imwrite(tmp / "images" / source.name / name, image)
                if masks is not None:
                    got = next(masks, None)
                    if got is None:
                        raise AvatarkitError(f"masks: {mask_sources[source.name].path} has fewer masks than {source.path} has frames")
                    mask = prepare(got[1] if got[1].ndim == 2 else cv2.cvtColor(got[1], cv2.COLOR_BGR2GRAY))
                    _imwrite(tmp / "masks" / source.name / name, mask)
                elif subtract is not None:
                    _imwrite(tmp / "masks" / source.name / name, (subtract(image) * 255).astype(np.uint8))
                bar.update(1)
            counts[source.name] = n
    if not counts or not any(counts.values()):
        raise AvatarkitError(f"input: {settings.input} gave no frames")
    if len(set(counts.values())) > 1:
        raise AvatarkitError(f"input: cameras give different frame counts {counts}; every camera must film the same frames")
    return sizes, next(iter(counts.values()))


def _preparer(settings, cam: Calibrated, picture: np.ndarray, source: Source):
    """A function that undistorts and resizes a picture of camera ``cam``, and the output size and K."""
    h, w = picture.shape[:2]
    if cam.width and (cam.width, cam.height) != (w, h):
        raise AvatarkitError(f"{source.path}: frames are {w}x{h}, the calibration of {source.name} is {cam.width}x{cam.height}")
    out_w, out_h = max(1, round(w * settings.resize)), max(1, round(h * settings.resize))
    # With pixel centres at +0.5, resizing scales K's rows exactly by the size ratio.
    K = np.diag([out_w / w, out_h / h, 1.0]) @ cam.K
    K_cv = avatarkit_to_opencv_K(cam.K)
    distorted = bool(np.any(cam.dist))

    def prepare(image: np.ndarray) -> np.ndarray:
        if image.shape[:2] != (h, w):
            raise AvatarkitError(f"{source.path}: a picture is {image.shape[1]}x{image.shape[0]}, the camera's frames are {w}x{h}")
        if distorted:
            image = cv2.undistort(image, K_cv, cam.dist)
        if (out_w, out_h) != (w, h):
            image = cv2.resize(image, (out_w, out_h), interpolation=cv2.INTER_AREA if settings.resize < 1 else cv2.INTER_LINEAR)
        return image

    return prepare, (out_w, out_h, K)


def _imwrite(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise AvatarkitError(f"{path}: could not be written")


__all__ = ["PreprocessSettings", "preprocess", "read_picture"]
