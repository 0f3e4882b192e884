"""The ``zjumocap`` format: ZJU-MoCap (original and InstantNVR's refined release), read unchanged.

``annots.npy`` (a pickled dict, read without running code) holds the cameras, ``cams``
with per-camera ``K``, ``D``, ``R`` and ``T`` (millimetres), and the image list ``ims``:
one entry per frame, ``{"ims": [path per camera]}``. Cameras are OpenCV:
``x_cam = R · x_world + T / 1000``. Masks sit beside the images under ``mask/``,
``mask_cihp/`` or ``masks/`` (same relative path, ``.png``); any non-zero value is
foreground. Per-frame SMPL files ``smpl_params/{n}.npy`` or ``params/{n}.npy`` hold
``Rh``, ``Th``, ``poses`` and ``shapes``, converted exactly to smplx arguments by
:func:`avatarkit.data.smpl_params.zju_to_smplx` with the pelvis joint of the SMPL model
file's ``J_regressor``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from avatarkit.data.base import DATASETS, SPLITS, Frame
from avatarkit.data.captured import CapturedFormat, Lens, opencv_to_avatarkit_K, readonly
from avatarkit.data.images import image_size
from avatarkit.data.listed_paths import listed_path
from avatarkit.data.nersemble import find_body_model
from avatarkit.safe_io.npyfiles import load_npy
from avatarkit.data.smpl_params import numeric, pelvis_joint, shape_vector, zju_to_smplx
from avatarkit.data.splits import merge_splits, select_cameras, select_frames
from avatarkit.errors import AvatarkitError

#: Published protocols. ``refine``: InstantNVR's (used by GART and GauHuman): train on
#: camera 4, 100 frames at step 5; evaluate the other cameras every 30th frame of that
#: range (novel view). ``arah``: the original-release monocular protocol of ARAH and
#: 3DGS-Avatar: camera "1" (index 0), frames 0-569; evaluate the other cameras every
#: 30th frame. Neither publishes a novel-pose set on these layouts; ``test`` here holds
#: the frames after the training range, every 30th, on all cameras.
PROTOCOLS: dict[str, dict[str, dict[str, Any]]] = {
    "refine": {
        "train": {"cameras": [4], "frames": [0, 500, 5]},
        "val": {"cameras": "others", "frames": [0, 500, 30]},
        "test": {"cameras": "all", "frames": [500, None, 30]},
    },
    "arah": {
        "train": {"cameras": [0], "frames": [0, 570, 1]},
        "val": {"cameras": "others", "frames": [0, 570, 30]},
        "test": {"cameras": "all", "frames": [570, None, 30]},
    },
}
_MASK_DIRS = ("mask", "mask_cihp", "masks")
_PARAM_DIRS = ("smpl_params", "params")
_NEUTRAL_NAMES = ("SMPL_NEUTRAL.pkl", "SMPL_NEUTRAL.npz", "basicmodel_neutral_lbs_10_207_0_v1.1.0.pkl",
                  "basicModel_neutral_lbs_10_207_0_v1.0.0.pkl", "smpl.pkl", "smpl.npz")


@DATASETS.register("zjumocap")
class ZjuMocapFormat(CapturedFormat):
    """Multi-view video with per-frame SMPL fits, in the ZJU-MoCap layout."""

    mask_rule = "nonzero"

    @dataclass
    class Config:
        """Settings of the ``zjumocap`` format.

        Attributes:
            root: the subject folder holding ``annots.npy`` (e.g. ``my_377``, ``CoreView_377``).
            protocol: ``refine`` (InstantNVR) or ``arah`` (original release, monocular).
            splits: per-split ``cameras``/``frames`` laid over the protocol's.
            smpl_model: the SMPL model file the fits were made with (for the pelvis joint of
                the Rh/Th conversion); empty: ``<root>/body_model/``.
            params_dir: ``smpl_params`` or ``params``; ``auto`` takes the first that exists.
            mask_dir: ``mask``, ``mask_cihp`` or ``masks``; ``auto`` takes the first that exists.
            param_offset: added to the frame index to name a parameter file when image
                names are not frame numbers (CoreView_313/315 count from 1: set 1).
            undistort: undistort images and masks with each camera's ``D``.
            background: RGB in 0..1 the subject is composited onto.
            cache_mb: bound of the decoded-image cache, in MiB.
        """

        root: str = ""
        protocol: str = "refine"
        splits: dict[str, Any] = field(default_factory=dict)
        smpl_model: Optional[str] = None
        params_dir: str = "auto"
        mask_dir: str = "auto"
        param_offset: int = 0
        undistort: bool = True
        background: tuple[float, float, float] = (1.0, 1.0, 1.0)
        cache_mb: float = 512.0

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        annots_path = self.root / "annots.npy"
        if not annots_path.is_file():
            raise AvatarkitError(f"{annots_path}: missing; 'data.root' must name a ZJU-MoCap subject folder")
        if cfg.protocol not in PROTOCOLS:
            raise AvatarkitError(f"data.protocol '{cfg.protocol}': expected one of {sorted(PROTOCOLS)}")
        cams, ims = _read_annots(annots_path)
        self._cams = cams
        self._model = self._find_model(cfg)
        self._param_dir = self._pick(cfg.params_dir, _PARAM_DIRS, "data.params_dir", required=True)
        self._mask_dir = self._pick(cfg.mask_dir, _MASK_DIRS, "data.mask_dir", required=False)
        splits = merge_splits(PROTOCOLS[cfg.protocol], cfg.splits, "data.splits")
        cameras = select_cameras(splits, list(range(len(cams))), "data.splits")
        frame_ids = select_frames(splits, len(ims), "data.splits")
        sizes: dict[int, tuple[int, int]] = {}
        self._param_files: dict[int, Path] = {}
        for split in SPLITS:
            frames = []
            for t in frame_ids[split]:
                for c in cameras[split]:
                    image = listed_path(self.root, ims[t][c], f"{annots_path}: ims[{t}]", "ims")
                    if c not in sizes:
                        sizes[c] = image_size(image)
                    cam = cams[c]
                    frames.append(Frame(image_path=image, mask_path=self._mask_path(ims[t][c]), K=cam["K_ak"],
                                        w2c=cam["w2c"], width=sizes[c][0], height=sizes[c][1], timestep=t,
                                        camera=c, split=split))  # fmt: skip
                self._param_files.setdefault(t, self._param_path(ims[t][0], t))
            self._frames[split] = frames
        self._params: dict[int, dict[str, np.ndarray]] = {}

    def _find_model(self, cfg: Config) -> Path | None:
        """The SMPL file for the pelvis joint: ``data.smpl_model`` or ``<root>/body_model/``."""
        if not cfg.smpl_model:
            return find_body_model(self.root, "smpl")
        from avatarkit.body_models.model_file import resolve

        # A folder resolves to the neutral model, as ZJU-MoCap's fits use; name the file for another.
        return resolve(str(cfg.smpl_model), "data.smpl_model: SMPL", _NEUTRAL_NAMES)

    def _pick(self, setting: str, options: tuple[str, ...], name: str, required: bool) -> str | None:
        if setting != "auto":
            if not (self.root / setting).is_dir():
                raise AvatarkitError(f"{name}: {self.root / setting} is not a folder")
            return setting
        for option in options:
            if (self.root / option).is_dir():
                return option
        if required:
            raise AvatarkitError(f"{self.root}: no SMPL parameter folder; expected one of {list(options)}")
        return None

    def _mask_path(self, image_rel: str) -> Path | None:
        """``images/01/000000.jpg`` -> ``<mask_dir>/01/000000.png``; ``Camera_B1/000000.jpg`` -> ``<mask_dir>/Camera_B1/000000.png``."""
        if self._mask_dir is None:
            return None
        parts = Path(image_rel).parts
        rel = Path(*parts[1:]) if parts and parts[0] == "images" else Path(image_rel)
        return (self.root / self._mask_dir / rel).with_suffix(".png")

    def _param_path(self, image_rel: str, t: int) -> Path:
        stem = Path(image_rel).stem
        n = int(stem) if stem.isdigit() else t + int(self.cfg.param_offset)
        return self.root / self._param_dir / f"{n}.npy"

    @property
    def body_model_path(self) -> Path | None:
        return self._model

    def lens(self, frame: Frame) -> Lens | None:
        cam = self._cams[frame.camera]
        return Lens(cam["K"], cam["D"]) if self.cfg.undistort else None

    def body_params(self, timestep: int) -> dict[str, np.ndarray]:
        if timestep not in self._params:
            path = self._param_files.get(timestep)
            if path is None:
                raise AvatarkitError(f"{self.root}: no frame lists timestep {timestep}")
            self._params[timestep] = self._convert(path)
        return {k: v.copy() for k, v in self._params[timestep].items()}

    def _convert(self, path: Path) -> dict[str, np.ndarray]:
        data = load_npy(path)
        if not isinstance(data, dict):
            raise AvatarkitError(f"{path}: expected a pickled dict with Rh, Th, poses, shapes; found {type(data).__name__}")
        missing = [k for k in ("Rh", "Th", "poses", "shapes") if k not in data]
        if missing:
            raise AvatarkitError(f"{path}: key(s) {missing} missing; keys present: {sorted(map(str, data))}")
        values = {}
        for key, size in (("Rh", 3), ("Th", 3), ("poses", 72)):
            value = numeric(data[key], key, path).reshape(-1)
            if value.size != size:
                raise AvatarkitError(f"{path}: '{key}' has {value.size} values, expected {size}")
            values[key] = value
        shapes = shape_vector(data["shapes"], "shapes", path)
        if self._model is None:
            raise AvatarkitError(
                f"{self.root}: converting Rh/Th needs the SMPL model's pelvis joint; set data.smpl_model "
                "(or body_model.model_path) to the SMPL file, or put it in <root>/body_model/"
            )
        return zju_to_smplx(values["Rh"], values["Th"], values["poses"], shapes, pelvis_joint(self._model, shapes))

    def _params_source(self, timestep: int) -> str:
        return str(self._param_files.get(timestep, f"timestep {timestep}"))


def _read_annots(path: Path) -> tuple[list[dict[str, np.ndarray]], list[list[str]]]:
    """Cameras (K, D, w2c, K in avatarkit's pixel convention) and image paths per frame."""
    annots = load_npy(path)
    if not isinstance(annots, dict) or "cams" not in annots or "ims" not in annots:
        raise AvatarkitError(f"{path}: expected a dict with 'cams' and 'ims'")
    cams = annots["cams"]
    if not isinstance(cams, dict):
        raise AvatarkitError(f"{path}: 'cams' must be a dict of per-camera lists K, R, T, D")
    missing = [k for k in ("K", "R", "T") if k not in cams]
    if missing:
        raise AvatarkitError(f"{path}: cams key(s) {missing} missing; keys present: {sorted(map(str, cams))}")
    for key in ("K", "R", "T", "D"):
        if key in cams and not isinstance(cams[key], (list, tuple, np.ndarray)):
            raise AvatarkitError(f"{path}: cams '{key}' must list one entry per camera, found {type(cams[key]).__name__}")
    n = len(cams["K"])
    for key in ("R", "T", "D"):
        if key in cams and len(cams[key]) != n:
            raise AvatarkitError(f"{path}: cams '{key}' lists {len(cams[key])} cameras, 'K' lists {n}")
    out = []
    for c in range(n):
        where = f"{path} cams[{c}]"
        K = numeric(cams["K"][c], "K", where)
        R = numeric(cams["R"][c], "R", where)
        T = numeric(cams["T"][c], "T", where).reshape(-1)
        D = numeric(cams["D"][c], "D", where).reshape(-1) if "D" in cams else np.zeros(5)
        if K.shape != (3, 3) or R.shape != (3, 3) or T.size != 3:
            raise AvatarkitError(f"{where}: K, R must be 3x3 and T 3 values; got {list(K.shape)}, {list(R.shape)}, {T.size}")
        if D.size not in (4, 5, 8, 12, 14):
            raise AvatarkitError(f"{where}: 'D' has {D.size} coefficients, expected OpenCV's 4, 5, 8, 12 or 14")
        # R is stored at low precision: project it back onto the rotations (nearest in Frobenius norm).
        u, s, vt = np.linalg.svd(R)
        if np.linalg.det(u @ vt) < 0 or s.min() < 0.9 or s.max() > 1.1:
            raise AvatarkitError(f"{where}: 'R' is not a rotation (singular values {np.round(s, 3).tolist()})")
        w2c = np.eye(4)
        w2c[:3, :3] = u @ vt
        w2c[:3, 3] = T / 1000.0  # millimetres
        out.append({"K": K, "D": D, "K_ak": readonly(opencv_to_avatarkit_K(K)), "w2c": readonly(w2c)})
    ims = annots["ims"]
    if not isinstance(ims, (list, tuple, np.ndarray)) or len(ims) == 0:
        raise AvatarkitError(f"{path}: 'ims' must list the frames, found {type(ims).__name__}")
    frames = []
    for t, entry in enumerate(ims):
        paths = entry.get("ims") if isinstance(entry, dict) else None
        if not isinstance(paths, (list, tuple, np.ndarray)):
            raise AvatarkitError(f"{path}: ims[{t}] must be {{'ims': [image path per camera]}}, got {entry!r:.80}")
        paths = [str(p).replace("\\", "/") for p in paths]
        if len(paths) != n:
            raise AvatarkitError(f"{path}: ims[{t}] lists {len(paths)} images, cams lists {n} cameras")
        frames.append(paths)
    return out, frames
