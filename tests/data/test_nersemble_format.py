"""The nersemble loader on hand-written GaussianAvatars-layout data."""

import json
import math

import cv2
import numpy as np
import pytest

from avatarkit.data import DATASETS
from avatarkit.errors import AvatarkitError
from nersemble_layout import ANGLE_X, H, W, flame_npz, write_ga_dataset


@pytest.fixture
def root(tmp_path):
    return write_ga_dataset(tmp_path / "subject")


def _build(root, **kw):
    return DATASETS.build({"name": "nersemble", "root": str(root), **kw})


def test_splits_cameras_and_intrinsics(root):
    ds = _build(root)
    assert [len(ds.frames(s)) for s in ("train", "val", "test")] == [4, 2, 1]
    assert ds.timesteps("train") == [0, 1] and ds.body_kind == "flame"
    f = ds.frames("train")[0]
    focal = 0.5 * W / math.tan(0.5 * ANGLE_X)
    np.testing.assert_allclose(f.K, [[focal, 0, W / 2], [0, focal, H / 2], [0, 0, 1]], rtol=1e-6)
    assert f.image_path.suffix == ".png" and f.image_path.is_file()  # suffix added to a Blender path
    v = ds.frames("val")[0]
    np.testing.assert_allclose(v.K, [[10, 0, 4.5], [0, 11, 2.5], [0, 0, 1]])
    assert (f.width, f.height, v.camera) == (W, H, 2)


def test_opengl_c2w_becomes_opencv_w2c(root):
    # The GL camera sits at z = 2 looking down -z: the origin is 2 m in front (OpenCV +z),
    # world +x is image right and world +y is image up (smaller row).
    f = _build(root).frames("train")[0]
    cam = f.w2c @ np.array([[0, 0, 0, 1], [0.1, 0, 0, 1], [0, 0.1, 0, 1]], np.float32).T  # [4, 3]
    np.testing.assert_allclose(cam[2, 0], 2.0, rtol=1e-6)
    uv = (f.K @ cam[:3]) / cam[2]
    assert uv[0, 1] > uv[0, 0] and uv[1, 2] < uv[1, 0]
    np.testing.assert_allclose(uv[:2, 0], [W / 2, H / 2], atol=1e-5)


def test_rgba_is_composited_on_the_background_and_masks_are_read(root):
    ds = _build(root, background=[0.0, 1.0, 0.0])
    f = ds.frames("train")[1]
    rgb, mask = ds.load(f)
    raw = cv2.imread(str(f.image_path), cv2.IMREAD_UNCHANGED).astype(np.float32) / 255
    alpha = raw[..., 3:]
    expected = raw[..., 2::-1] * alpha + np.array([0, 1, 0]) * (1 - alpha)
    np.testing.assert_allclose(rgb, expected, atol=1e-6)
    assert rgb.dtype == np.float32 and rgb.shape == (H, W, 3)
    np.testing.assert_array_equal(mask, cv2.imread(str(f.mask_path), cv2.IMREAD_GRAYSCALE) / 255.0)
    assert mask.dtype == np.float32 and not rgb.flags.writeable


def test_flame_keys_become_smplx_names(root):
    ds = _build(root)
    p = ds.body_params(1)
    raw = flame_npz(1)
    np.testing.assert_allclose(p["leye_pose"], raw["eyes_pose"][0, :3], rtol=1e-6)
    np.testing.assert_allclose(p["reye_pose"], raw["eyes_pose"][0, 3:], rtol=1e-6)
    np.testing.assert_allclose(p["transl"], raw["translation"][0], rtol=1e-6)
    np.testing.assert_allclose(p["global_orient"], raw["rotation"][0], rtol=1e-6)
    np.testing.assert_allclose(p["expression"], raw["expr"][0], rtol=1e-6)
    shapes = {k: v.shape for k, v in p.items()}
    assert shapes == {"betas": (300,), "expression": (100,), "global_orient": (3,), "transl": (3,),
                      "neck_pose": (3,), "jaw_pose": (3,), "leye_pose": (3,), "reye_pose": (3,)}  # fmt: skip


def test_restarted_test_timesteps_are_shifted_past_training_ones(root):
    ds = _build(root)
    (t,) = ds.timesteps("test")
    assert t == 2
    np.testing.assert_allclose(ds.body_params(t)["betas"], flame_npz(100)["shape"], rtol=1e-6)


def test_image_cache_stays_within_its_bound(root):
    ds = _build(root, cache_mb=2 * H * W * 16 / 2**20)  # room for two decoded frames
    frames = ds.frames("train")
    first = [ds.load(f)[0].copy() for f in frames]
    assert ds._cache.nbytes <= 2 * H * W * 16
    np.testing.assert_array_equal(ds.load(frames[0])[0], first[0])


def test_body_model_path_and_missing_root(root, tmp_path):
    assert _build(root).body_model_path is None
    (root / "body_model").mkdir()
    np.savez(root / "body_model" / "flame.npz", x=np.zeros(1))
    assert _build(root).body_model_path == root / "body_model" / "flame.npz"
    with pytest.raises(AvatarkitError, match="transforms_train.json"):
        _build(tmp_path / "nowhere")


def _relist(root, key: str, value: str) -> None:
    """The first train frame's ``key`` set to ``value``."""
    path = root / "transforms_train.json"
    listing = json.loads(path.read_text())
    listing["frames"][0][key] = value
    path.write_text(json.dumps(listing))


def test_union_datasets_read_sequences_beside_the_root(tmp_path):
    """VHAP's combine_nerf_datasets.py lists '../<sequence>/images/…' in the combined folder."""
    sequence = write_ga_dataset(tmp_path / "306_EMO-1")
    union = tmp_path / "UNION_306"
    union.mkdir()
    for split in ("train", "val", "test"):
        listing = json.loads((sequence / f"transforms_{split}.json").read_text())
        for frame in listing["frames"]:
            for key in ("file_path", "fg_mask_path", "flame_param_path"):
                frame[key] = f"../{sequence.name}/{frame[key]}"
        (union / f"transforms_{split}.json").write_text(json.dumps(listing))
    (union / "canonical_flame_param.npz").write_bytes((sequence / "canonical_flame_param.npz").read_bytes())
    ds = _build(union)
    f = ds.frames("train")[0]
    assert f.image_path.is_file() and f.image_path.parent.parent.name == sequence.name
    np.testing.assert_allclose(ds.body_params(0)["betas"], flame_npz(0)["shape"], rtol=1e-6)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("file_path", "../../etc/passwd", "leads outside"),
        ("file_path", "images/../../..", "leads outside"),
        ("file_path", "..", "leads outside"),
        ("fg_mask_path", "/etc/passwd", "absolute path"),
        ("flame_param_path", "C:\\Users\\x.npz", "absolute path"),
        ("file_path", "images/a\x00b.png", "NUL"),
    ],
)
def test_listed_paths_leading_elsewhere_are_refused(root, key, value, message):
    _relist(root, key, value)
    with pytest.raises(AvatarkitError) as info:
        _build(root)
    text = str(info.value)
    assert "transforms_train.json" in text and f"'{key}'" in text and message in text, text
