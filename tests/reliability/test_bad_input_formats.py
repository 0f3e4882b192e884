"""Bad data in the peoplesnapshot, zjumocap and colmap layouts: one error naming the file, before training.

Each case damages a private copy of a small synthetic subject written by ``avatarkit
synth layout=...`` and expects :class:`AvatarkitError` from building and validating
the dataset, naming the damaged file; a subset runs ``avatarkit train`` in a
subprocess and checks the one-line report, the exit status and that no run folder is
left behind.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest

from avatarkit.data import DATASETS
from avatarkit.safe_io.npyfiles import load_npy, save_pickled_npy
from avatarkit.errors import AvatarkitError

SPLITS = {
    "zjumocap": {"train": {"cameras": [0, 1], "frames": [0, 3, 1]}, "val": {"cameras": "others", "frames": [0, 3, 1]},
                 "test": {"cameras": "all", "frames": [3, None, 1]}},
    "colmap": {"val": {"cameras": ["cam02"]}, "test": {"frames": [3, None, 1]}},
    "peoplesnapshot": {},
}  # fmt: skip


@pytest.fixture(scope="module")
def subjects(tmp_path_factory) -> dict[str, Path]:
    from avatarkit.data.synth.layouts import write_layout

    root = tmp_path_factory.mktemp("bad_formats")
    return {name: write_layout(root / name, name, seed=0, resolution=24, n_cameras=3, n_frames=4, variant="procedural")
            for name in SPLITS}  # fmt: skip


def _copy(subjects: dict[str, Path], name: str, tmp_path: Path) -> Path:
    """A private copy to damage; the (large, read-only) body model is linked, not copied."""
    root = Path(shutil.copytree(subjects[name], tmp_path / name, ignore=shutil.ignore_patterns("body_model")))
    (root / "body_model").symlink_to(subjects[name] / "body_model", target_is_directory=True)
    return root


def _validate(name: str, root: Path) -> None:
    cfg = {"name": name, "root": str(root)}
    if SPLITS[name]:
        cfg["splits"] = SPLITS[name]
    DATASETS.build(cfg).validate()


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _wrong_size_png(path: Path) -> None:
    cv2.imwrite(str(path), np.zeros((7, 9), np.uint8))


def _zju_drop_camera(root: Path) -> Path:
    annots = load_npy(root / "annots.npy")
    annots["ims"][2]["ims"] = annots["ims"][2]["ims"][:-1]
    save_pickled_npy(root / "annots.npy", annots)
    return root / "annots.npy"


def _zju_extra_K(root: Path) -> Path:
    annots = load_npy(root / "annots.npy")
    annots["cams"]["K"].append(annots["cams"]["K"][0])
    save_pickled_npy(root / "annots.npy", annots)
    return root / "annots.npy"


def _zju_nan(root: Path) -> Path:
    path = root / "smpl_params" / "1.npy"
    params = load_npy(path)
    params["poses"][0, 20] = np.nan
    save_pickled_npy(path, params)
    return path


def _ps_nan(root: Path) -> Path:
    for path in sorted((root / "poses").glob("*.npz")):
        data = dict(np.load(path))
        data["body_pose"][0, 5] = np.nan
        np.savez(path, **data)
    return root / "poses" / "anim_nerf_train.npz"


def _ps_mask_wrong_size(root: Path) -> Path:
    path = root / "masks" / "mask_0001.npy"
    np.save(path, np.ones((5, 5), np.uint8))
    return path


def _ps_missing_mask(root: Path) -> Path:
    (root / "masks" / "mask_0002.npy").unlink()
    return root / "masks" / "mask_0002.npy"


def _colmap_nan(root: Path) -> Path:
    data = dict(np.load(root / "smpl_params.npz"))
    data["transl"][2, 1] = np.inf
    np.savez(root / "smpl_params.npz", **data)
    return root / "smpl_params.npz"


def _colmap_extra_frame(root: Path) -> Path:
    shutil.copy(root / "images" / "cam01" / "000000.png", root / "images" / "cam01" / "000009.png")
    return root / "images" / "cam01" / "000009.png"


def _colmap_extra_camera(root: Path) -> Path:
    shutil.copytree(root / "images" / "cam01", root / "images" / "cam07")
    return root / "images" / "cam07"


def _damage_file(rel: str, fn: Callable[[Path], None]) -> Callable[[Path], Path]:
    def damage(root: Path) -> Path:
        fn(root / rel)
        return root / rel

    return damage


CASES: dict[str, dict[str, Callable[[Path], Path]]] = {
    "zjumocap": {
        "missing_image": _damage_file("images/01/000002.png", Path.unlink),
        "truncated_image": _damage_file("images/00/000001.png", _truncate),
        "mask_wrong_size": _damage_file("mask/02/000000.png", _wrong_size_png),
        "missing_mask": _damage_file("mask/00/000003.png", Path.unlink),
        "image_list_short_of_cameras": _zju_drop_camera,
        "camera_lists_disagree": _zju_extra_K,
        "nan_in_pose": _zju_nan,
        "truncated_params": _damage_file("smpl_params/0.npy", _truncate),
        "missing_params": _damage_file("smpl_params/3.npy", Path.unlink),
        "truncated_annots": _damage_file("annots.npy", _truncate),
    },
    "peoplesnapshot": {
        "missing_image": _damage_file("images/image_0003.png", Path.unlink),
        "truncated_image": _damage_file("images/image_0000.png", _truncate),
        "mask_wrong_size": _ps_mask_wrong_size,
        "masks_not_matching_images": _ps_missing_mask,
        "truncated_mask": _damage_file("masks/mask_0001.npy", _truncate),
        "nan_in_pose": _ps_nan,
        "truncated_poses": _damage_file("poses/anim_nerf_test.npz", _truncate),
        "truncated_camera": _damage_file("cameras.npz", _truncate),
    },
    "colmap": {
        "missing_image": _damage_file("images/cam02/000001.png", Path.unlink),
        "truncated_image": _damage_file("images/cam00/000003.png", _truncate),
        "mask_wrong_size": _damage_file("masks/cam01/000002.png", _wrong_size_png),
        "frames_not_matching_across_cameras": _colmap_extra_frame,
        "camera_folder_not_in_model": _colmap_extra_camera,
        "nan_in_pose": _colmap_nan,
        "truncated_params": _damage_file("smpl_params.npz", _truncate),
        "truncated_model": _damage_file("sparse/0/images.bin", _truncate),
    },
}


@pytest.mark.parametrize("name,case", [(n, c) for n in CASES for c in CASES[n]])
def test_bad_data_names_the_file(subjects, tmp_path, name: str, case: str):
    root = _copy(subjects, name, tmp_path)
    target = CASES[name][case](root)
    with pytest.raises(AvatarkitError) as info:
        _validate(name, root)
    message = str(info.value)
    assert message.strip() and "\n" not in message.strip(), message
    assert target.name in message, f"{target.name!r} not named in: {message}"


@pytest.mark.parametrize("name", sorted(CASES))
def test_intact_subjects_validate(subjects, tmp_path, name: str):
    _validate(name, _copy(subjects, name, tmp_path))


_CLI = {"zjumocap": "truncated_image", "peoplesnapshot": "nan_in_pose", "colmap": "mask_wrong_size"}


@pytest.mark.parametrize("name", sorted(_CLI))
def test_train_command_refuses_before_writing(subjects, tmp_path, name: str):
    root = _copy(subjects, name, tmp_path)
    target = CASES[name][_CLI[name]](root)
    overrides = ["method=gaussianavatars", "body_model=smpl", f"data={name}", f"data.root={root}", "debug=tiny"]
    if name == "zjumocap":
        overrides += ["data.splits.train.cameras=[0,1]", "data.splits.train.frames=[0,3,1]", "data.splits.test.frames=[3,null,1]"]
    env = {k: v for k, v in os.environ.items() if k not in ("HYDRA_FULL_ERROR", "AVATARKIT_DEBUG")}
    result = subprocess.run([sys.executable, "-m", "avatarkit", "train", *overrides], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=300)  # fmt: skip
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr and len(lines) == 1, result.stderr
    assert target.name in lines[0], lines[0]
    outputs = tmp_path / "outputs"
    assert not (outputs.exists() and any(outputs.rglob("*"))), list(outputs.rglob("*"))
