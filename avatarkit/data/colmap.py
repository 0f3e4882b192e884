"""The ``colmap`` format: a multi-view capture calibrated by COLMAP, with per-frame SMPL fits.

Any rig of static cameras works: the COLMAP model (read with pycolmap, binary or text,
COLMAP 3.x or 4.x) gives one registered image per camera, and the camera's name is that
image's folder (``cam00/000000.png`` -> ``cam00``) or, for a name without folder, its
stem (``cam00.png`` -> ``cam00``). Frames are ``images/<camera>/<frame>.<png|jpg>``,
the same frame names for every camera, masks ``masks/<camera>/<frame>.png``, and the
body fit one file, ``smpl_params.npz`` (see docs/data.md). ``avatarkit preprocess``
writes this layout.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from avatarkit.data.base import DATASETS, SPLITS, Frame
from avatarkit.data.captured import CapturedFormat, Lens, avatarkit_to_opencv_K, readonly
from avatarkit.data.nersemble import find_body_model
from avatarkit.safe_io.npyfiles import load_npz
from avatarkit.data.smpl_params import per_frame, shape_vector, smpl_record
from avatarkit.data.splits import merge_splits, select_cameras, select_frames
from avatarkit.errors import AvatarkitError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

#: Default splits: every camera and frame trains; name cameras in ``val`` to hold them
#: out (novel view) and give ``test`` frames to hold timesteps out (novel pose).
DEFAULT_SPLITS: dict[str, dict[str, Any]] = {
    "train": {"cameras": "all", "frames": [0, None, 1]},
    "val": {"cameras": [], "frames": [0, None, 1]},
    "test": {"cameras": "all", "frames": []},
}


@dataclass(frozen=True)
class ColmapCamera:
    """One camera of the model in avatarkit's conventions.

    Attributes:
        name: the camera's name (its image folder).
        K: pinhole intrinsics, pixel centres at +0.5 (COLMAP's convention too). [3, 3]
        w2c: OpenCV world-to-camera. [4, 4]
        width: image width.
        height: image height.
        dist: OpenCV distortion coefficients, zeros for pinhole models. [N]
    """

    name: str
    K: np.ndarray
    w2c: np.ndarray
    width: int
    height: int
    dist: np.ndarray


def camera_name(image_name: str) -> str:
    """``cam00/000000.png`` -> ``cam00``; ``cam00.png`` -> ``cam00``."""
    parts = Path(image_name.replace("\\", "/")).parts
    return parts[-2] if len(parts) > 1 else Path(image_name).stem


def pinhole_and_distortion(model: str, params: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(fx, fy, cx, cy) and OpenCV distortion coefficients of a COLMAP camera model."""
    p = [float(v) for v in params]
    if model == "SIMPLE_PINHOLE":
        return np.array([p[0], p[0], p[1], p[2]]), np.zeros(4)
    if model == "PINHOLE":
        return np.array(p[:4]), np.zeros(4)
    if model == "SIMPLE_RADIAL":
        return np.array([p[0], p[0], p[1], p[2]]), np.array([p[3], 0, 0, 0])
    if model == "RADIAL":
        return np.array([p[0], p[0], p[1], p[2]]), np.array([p[3], p[4], 0, 0])
    if model == "OPENCV":
        return np.array(p[:4]), np.array(p[4:8])
    if model == "FULL_OPENCV":
        return np.array(p[:4]), np.array(p[4:12])
    raise AvatarkitError(f"{where}: camera model {model} is not supported; expected a pinhole or OpenCV-style model "
                         "(SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV)")  # fmt: skip


#: Memory the COLMAP reader may take: its interpreter, plus a multiple of the model's bytes.
READER_BASE_BYTES = 2 << 30
READER_BYTES_PER_FILE_BYTE = 64

#: Reads a model with pycolmap under an address-space limit and prints what ``read_model``
#: needs as JSON. pycolmap trusts the counts in binary files: a 200-byte model declaring
#: 10^12 track elements took 16.7 GB before failing, one declaring 10^8 keypoints in an
#: image loaded, at 5.7 GB. Here such a file fails within its limit instead.
_READER = r"""
import json, sys
try:
    import resource
    resource.setrlimit(resource.RLIMIT_AS, (int(sys.argv[2]),) * 2)
except ImportError:  # not POSIX: no bound
    pass
try:
    import pycolmap
    rec = pycolmap.Reconstruction(sys.argv[1])
except MemoryError as exc:
    sys.exit("MEMORY " + " ".join(str(exc).split()))
except Exception as exc:
    sys.exit(f"{type(exc).__name__}: {' '.join(str(exc).split())}")
images = []
for im in rec.images.values():
    cam = rec.cameras[im.camera_id]
    pose = im.cam_from_world().matrix().tolist() if im.has_pose else None
    images.append({"name": im.name, "camera_id": im.camera_id, "model": cam.model_name, "params": list(cam.params),
                   "width": int(cam.width), "height": int(cam.height), "cam_from_world": pose})
print(json.dumps(images))
"""


def _read_images(folder: Path) -> list[dict[str, Any]]:
    """The model's images with their cameras, read in a child process whose memory is
    bounded by the model's size (see ``_READER``)."""
    files = sorted(p for p in folder.iterdir() if p.is_file())
    limit = READER_BASE_BYTES + READER_BYTES_PER_FILE_BYTE * sum(p.stat().st_size for p in files)
    # One malloc arena and one OpenMP thread: on a many-core machine their reserved address
    # space alone would approach the bound.
    env = os.environ | {"MALLOC_ARENA_MAX": "1", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", _READER, str(folder), str(limit)], env=env, capture_output=True, text=True)
    if done.returncode == 0:
        return json.loads(done.stdout)
    listed = ", ".join(p.name for p in files) or "no files"
    said = (done.stderr.strip().splitlines() or [f"exit status {done.returncode}"])[-1]
    if said.startswith("MEMORY"):
        raise AvatarkitError(f"{folder}: the COLMAP model [{listed}] declares more than its files hold (reading it "
                             f"needed over {limit >> 20} MiB, the bound for files of their size: {said[7:]}); "
                             "truncated or damaged")  # fmt: skip
    raise AvatarkitError(f"{folder}: not a readable COLMAP model [{listed}] ({said})")


def read_model(folder: Path) -> dict[str, ColmapCamera]:
    """The registered cameras of a COLMAP model folder, by camera name.

    Args:
        folder: holds ``cameras``, ``images`` (and ``points3D``, 4.x ``rigs``/``frames``)
            as ``.bin`` or ``.txt``.
    """
    if not folder.is_dir():
        raise AvatarkitError(f"{folder}: COLMAP model folder missing (set data.model)")
    cameras: dict[str, ColmapCamera] = {}
    first: dict[str, str] = {}
    for image in sorted(_read_images(folder), key=lambda im: im["name"]):
        where = f"{folder}: image '{image['name']}'"
        if image["cam_from_world"] is None:
            raise AvatarkitError(f"{where} has no pose (not registered)")
        name = camera_name(image["name"])
        if name in ("", ".", "..") or "\x00" in name:  # the name becomes the camera's frames folder
            raise AvatarkitError(f"{where}: its folder '{name}' is not a camera name; expected <camera>/<frame> or <camera>.<ext>")
        if name in cameras:
            raise AvatarkitError(f"{where} is a second image of camera '{name}' (first: '{first[name]}'); keep one per camera")
        f, dist = pinhole_and_distortion(image["model"], np.asarray(image["params"], np.float64),
                                         f"{where} (camera {image['camera_id']})")  # fmt: skip
        K = np.array([[f[0], 0, f[2]], [0, f[1], f[3]], [0, 0, 1]])
        w2c = np.eye(4)
        w2c[:3] = np.asarray(image["cam_from_world"], np.float64)
        if not (np.isfinite(K).all() and np.isfinite(w2c).all() and f[0] > 0 and f[1] > 0):
            raise AvatarkitError(f"{where}: non-finite or non-positive camera parameters")
        cameras[name] = ColmapCamera(name, readonly(K), readonly(w2c), image["width"], image["height"], dist)
        first[name] = image["name"]
    if not cameras:
        raise AvatarkitError(f"{folder}: the COLMAP model has no registered images")
    return cameras


def list_frames(folder: Path, names: list[str]) -> tuple[list[str], dict[str, dict[str, Path]]]:
    """Frame names common to every camera folder, and each camera's files by frame name."""
    files: dict[str, dict[str, Path]] = {}
    for name in names:
        cam_dir = folder / name
        if not cam_dir.is_dir():
            raise AvatarkitError(f"{cam_dir}: missing; the COLMAP model has camera '{name}', so its frames must be there")
        files[name] = {p.stem: p for p in sorted(cam_dir.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES}
        if not files[name]:
            raise AvatarkitError(f"{cam_dir}: no {'/'.join(IMAGE_SUFFIXES)} frames")
    extra = sorted(p.name for p in folder.iterdir() if p.is_dir() and p.name not in names) if folder.is_dir() else []
    if extra:
        raise AvatarkitError(f"{folder}: folder(s) {extra} have no camera in the COLMAP model (it has {names})")
    reference = names[0]
    stems = list(files[reference])
    for name in names[1:]:
        if list(files[name]) != stems:
            missing = sorted(set(stems) - set(files[name]))
            surplus = sorted(set(files[name]) - set(stems))
            what = (f"{folder / name / files[reference][missing[0]].name}: missing" if missing
                    else f"{files[name][surplus[0]]}: no such frame in {folder / reference}")  # fmt: skip
            raise AvatarkitError(
                f"{what}; every camera must list the same frames ({folder / name}: {len(files[name])}, "
                f"{folder / reference}: {len(stems)})"
            )
    return stems, files


def write_model(folder: Path, names: list[str], K: np.ndarray, w2c: np.ndarray, width, height,
                image_names: list[str] | None = None) -> Path:  # fmt: skip
    """A COLMAP model of known pinhole cameras (no points), written with pycolmap.

    Args:
        folder: the model folder (created).
        names: camera names; image ``<name>/000000.png`` stands for each unless ``image_names``.
        K: avatarkit intrinsics (pixel centres at +0.5, as COLMAP's). [C, 3, 3]
        w2c: OpenCV world-to-camera. [C, 4, 4]
        width: image width, one for all or one per camera.
        height: image height, likewise.
        image_names: the model's image name per camera.
    """
    import pycolmap

    widths = np.broadcast_to(np.asarray(width), (len(names),))
    heights = np.broadcast_to(np.asarray(height), (len(names),))
    rec = pycolmap.Reconstruction()
    for c, name in enumerate(names):
        cam = pycolmap.Camera.create_from_model_name(c + 1, "PINHOLE", float(K[c][0, 0]), int(widths[c]), int(heights[c]))
        cam.params = [float(K[c][0, 0]), float(K[c][1, 1]), float(K[c][0, 2]), float(K[c][1, 2])]
        rec.add_camera_with_trivial_rig(cam)
        image = pycolmap.Image(name=image_names[c] if image_names else f"{name}/000000.png", camera_id=c + 1, image_id=c + 1)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(w2c[c][:3, :3], np.float64)), np.asarray(w2c[c][:3, 3], np.float64))
        rec.add_image_with_trivial_frame(image, pose)
    folder.mkdir(parents=True, exist_ok=True)
    rec.write(str(folder))
    return folder


@DATASETS.register("colmap")
class ColmapFormat(CapturedFormat):
    """A COLMAP-calibrated multi-view capture with per-frame SMPL parameters."""

    mask_rule = "soft"

    @dataclass
    class Config:
        """Settings of the ``colmap`` format.

        Attributes:
            root: the capture folder.
            model: the COLMAP model folder, relative to ``root``.
            images: frames folder (one sub-folder per camera), relative to ``root``.
            masks: masks folder, same structure; optional (no folder: no masks).
            params: the SMPL parameter file, relative to ``root``.
            splits: per-split ``cameras`` (names) and ``frames`` laid over the defaults.
            undistort: undistort images of cameras with a distortion model.
            background: RGB in 0..1 the subject is composited onto.
            cache_mb: bound of the decoded-image cache, in MiB.
        """

        root: str = ""
        model: str = "sparse/0"
        images: str = "images"
        masks: str = "masks"
        params: str = "smpl_params.npz"
        splits: dict[str, Any] = field(default_factory=dict)
        undistort: bool = True
        background: tuple[float, float, float] = (1.0, 1.0, 1.0)
        cache_mb: float = 512.0

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        if not self.root.is_dir():
            raise AvatarkitError(f"{self.root}: missing; 'data.root' must name a colmap-layout capture folder")
        self._cameras = read_model(self.root / cfg.model)
        names = sorted(self._cameras)
        stems, files = list_frames(self.root / cfg.images, names)
        self._params_path = self.root / cfg.params
        self._sequence = _read_sequence(self._params_path, len(stems))
        mask_dir = self.root / cfg.masks
        splits = merge_splits(DEFAULT_SPLITS, cfg.splits, "data.splits")
        cameras = select_cameras(splits, names, "data.splits")
        frame_ids = select_frames(splits, len(stems), "data.splits")
        for split in SPLITS:
            frames = []
            for t in frame_ids[split]:
                for name in cameras[split]:
                    cam = self._cameras[name]
                    mask = mask_dir / name / f"{stems[t]}.png" if mask_dir.is_dir() else None
                    frames.append(Frame(image_path=files[name][stems[t]], mask_path=mask, K=cam.K, w2c=cam.w2c,
                                        width=cam.width, height=cam.height, timestep=t, camera=names.index(name),
                                        split=split))  # fmt: skip
            self._frames[split] = frames
        self._names = names

    @property
    def camera_names(self) -> list[str]:
        """Camera names; ``Frame.camera`` indexes this list."""
        return list(self._names)

    @property
    def body_model_path(self) -> Path | None:
        return find_body_model(self.root, "smpl")

    def lens(self, frame: Frame) -> Lens | None:
        cam = self._cameras[self._names[frame.camera]]
        return Lens(avatarkit_to_opencv_K(cam.K), cam.dist) if self.cfg.undistort else None

    def body_params(self, timestep: int) -> dict[str, np.ndarray]:
        seq = self._sequence
        if not 0 <= timestep < len(seq["transl"]):
            raise AvatarkitError(f"{self._params_path}: no timestep {timestep}")
        betas = seq["betas"] if seq["betas"].ndim == 1 else seq["betas"][timestep]
        return smpl_record(betas, seq["global_orient"][timestep], seq["body_pose"][timestep], seq["transl"][timestep])

    def _params_source(self, timestep: int) -> str:
        return str(self._params_path)


def _read_sequence(path: Path, n_frames: int) -> dict[str, np.ndarray]:
    """``smpl_params.npz``: ``betas [S]`` (or ``[T, S]``) and per-frame pose and translation."""
    if not path.is_file():
        raise AvatarkitError(f"{path}: SMPL parameter file missing (betas, global_orient, body_pose, transl; see docs/data.md)")
    data = load_npz(path)
    missing = [k for k in ("betas", "global_orient", "body_pose", "transl") if k not in data]
    if missing:
        raise AvatarkitError(f"{path}: key(s) {missing} missing; keys present: {sorted(data)}")
    betas = np.asarray(data["betas"])
    if betas.ndim == 2 and betas.shape[0] == n_frames > 1:
        betas = per_frame(betas, "betas", None, n_frames, path)  # one shape per frame
    else:
        betas = shape_vector(betas, "betas", path)
    out = {"betas": betas}
    for key, size in (("global_orient", 3), ("body_pose", 69), ("transl", 3)):
        out[key] = per_frame(data[key], key, size, n_frames, path)
    return out
