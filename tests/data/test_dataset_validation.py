"""Bad data is refused before training, naming the file and what is wrong."""

import json
import shutil

import cv2
import numpy as np
import pytest

from avatarkit.data import DATASETS
from avatarkit.data.synth import make_subject
from avatarkit.errors import AvatarkitError


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    return make_subject(tmp_path_factory.mktemp("valid") / "head", "head", seed=1, resolution=16, n_cameras=2,
                        n_frames=2, variant="procedural")  # fmt: skip


@pytest.fixture
def subject(pristine, tmp_path):
    return shutil.copytree(pristine, tmp_path / "head")


def _validate(root):
    DATASETS.build({"name": "nersemble", "root": str(root)}).validate()


def test_a_good_subject_passes(subject):
    _validate(subject)


def test_missing_image(subject):
    (subject / "images" / "00000_00.png").unlink()
    with pytest.raises(AvatarkitError, match=r"00000_00\.png: file missing"):
        _validate(subject)


def test_mask_of_the_wrong_size(subject):
    cv2.imwrite(str(subject / "fg_masks" / "00000_00.png"), np.zeros((8, 16), np.uint8))
    with pytest.raises(AvatarkitError, match=r"fg_masks/00000_00\.png: mask is 16x8, its image 00000_00\.png is 16x16"):
        _validate(subject)


def test_image_of_the_wrong_size(subject):
    cv2.imwrite(str(subject / "images" / "00000_00.png"), np.zeros((16, 12, 4), np.uint8))
    with pytest.raises(AvatarkitError, match=r"images/00000_00\.png: image is 12x16, the dataset says 16x16"):
        _validate(subject)


def test_nan_in_a_pose(subject):
    path = subject / "flame_param" / "00001.npz"
    data = dict(np.load(path))
    data["jaw_pose"][0, 1] = np.nan
    np.savez(path, **data)
    with pytest.raises(AvatarkitError, match=r"flame_param/00001\.npz: 'jaw_pose' has 1 NaN/Inf"):
        _validate(subject)


@pytest.mark.parametrize("keep", [0.1, 0.8])
def test_truncated_png(subject, keep):
    path = subject / "images" / "00001_01.png"
    data = path.read_bytes()
    path.write_bytes(data[: int(keep * len(data))])
    with pytest.raises(AvatarkitError, match=r"00001_01\.png: cannot be decoded"):
        _validate(subject)
    ds = DATASETS.build({"name": "nersemble", "root": str(subject)})
    with pytest.raises(AvatarkitError, match=r"00001_01\.png"):
        ds.load(next(f for s in ("train", "val", "test") for f in ds.frames(s) if f.image_path == path))


def test_missing_or_damaged_parameter_file(subject):
    (subject / "flame_param" / "00000.npz").write_bytes(b"not a zip")
    with pytest.raises(AvatarkitError, match=r"flame_param/00000\.npz: cannot be read as npz"):
        _validate(subject)
    (subject / "flame_param" / "00000.npz").unlink()
    with pytest.raises(AvatarkitError, match=r"flame_param/00000\.npz: body parameter file missing"):
        _validate(subject)


def test_bad_json_entries_name_the_frame(subject):
    path = subject / "transforms_val.json"
    data = json.loads(path.read_text())
    del data["frames"][0]["transform_matrix"]
    path.write_text(json.dumps(data))
    with pytest.raises(AvatarkitError, match=r"transforms_val\.json frames\[0\]: key 'transform_matrix' missing"):
        _validate(subject)
    path.write_text("{")
    with pytest.raises(AvatarkitError, match=r"transforms_val\.json: not valid JSON"):
        _validate(subject)
