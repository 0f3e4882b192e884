"""Malformed input for every loader and command ends in one clear error, never a traceback.

Most cases run in-process against the Python entry points and expect
:class:`AvatarkitError` naming the file or key; a representative subset runs the real
command line in a subprocess and checks its one-line report, its exit status and that
no run folder is left behind. Counts per category are listed in docs/reliability.md.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import resource
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from avatarkit.errors import AvatarkitError

from builders import FAST, compose_run

REPO = Path(__file__).resolve().parents[2]

# ---------------------------------------------------------------------------------------
# Shared valid inputs, built once per session and copied per case.


@pytest.fixture(scope="session")
def subject(tmp_path_factory) -> Path:
    from avatarkit.data.synth import make_subject

    root = tmp_path_factory.mktemp("bad_input") / "subject"
    make_subject(root, kind="head", seed=0, resolution=32, n_cameras=3, n_frames=4, variant="procedural")
    return root


@pytest.fixture
def copy(subject: Path, tmp_path: Path) -> Path:
    """A private copy of the valid subject for one case to damage.

    The loader never opens ``body_model/`` and it is most of the subject's bytes, so it
    stays behind: hundreds of copies would fill the disk.
    """
    return Path(shutil.copytree(subject, tmp_path / "subject", ignore=shutil.ignore_patterns("body_model")))


def validate(root: Path | str) -> None:
    from avatarkit.data.base import DATASETS

    DATASETS.build({"name": "nersemble", "root": str(root)}).validate()


def expect_error(fn: Callable[[], Any], *names: str) -> AvatarkitError:
    """Runs ``fn``; it must raise AvatarkitError whose message names each of ``names``."""
    with pytest.raises(AvatarkitError) as info:
        fn()
    message = str(info.value)
    assert message.strip() and "\n" not in message.strip(), message
    for name in names:
        assert name in message, f"{name!r} not named in: {message}"
    return info.value


def frames_json(root: Path, split: str) -> tuple[Path, dict]:
    path = root / f"transforms_{split}.json"
    return path, json.loads(path.read_text())


def first_listed(root: Path, split: str, key: str) -> Path:
    return root / frames_json(root, split)[1]["frames"][0][key]


# ---------------------------------------------------------------------------------------
# Dataset: image and mask files.

_PNG_DAMAGE = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]),
    "header_only": lambda p: p.write_bytes(p.read_bytes()[:16]),
    "not_an_image": lambda p: p.write_bytes(b"this is not a png\n" * 20),
    "zero_bytes": lambda p: p.write_bytes(b""),
    "missing": lambda p: p.unlink(),
    "directory": lambda p: (p.unlink(), p.mkdir()),
    "wrong_size": lambda p: _write_png(p, 48, 40),
}


def _write_png(path: Path, w: int, h: int) -> None:
    import cv2

    cv2.imwrite(str(path), np.full((h, w, 3), 128, np.uint8))


@pytest.mark.parametrize("split", ["train", "val", "test"])
@pytest.mark.parametrize("key", ["file_path", "fg_mask_path"])
@pytest.mark.parametrize("damage", sorted(_PNG_DAMAGE))
def test_damaged_image_or_mask(copy: Path, split: str, key: str, damage: str):
    target = first_listed(copy, split, key)
    _PNG_DAMAGE[damage](target)
    expect_error(lambda: validate(copy), target.name)


# ---------------------------------------------------------------------------------------
# Dataset: transforms json, frame by frame.

_REQUIRED = ("file_path", "transform_matrix", "flame_param_path")
_NUMERIC = ("camera_angle_x", "fl_x", "fl_y", "cx", "cy", "w", "h", "timestep_index", "camera_index")
_FRAME_KEYS = _REQUIRED + _NUMERIC + ("fg_mask_path",)
_VALUES = {
    "string": "abc",
    "list": [1, 2],
    "dict": {"a": 1},
    "nan": math.nan,
    "inf": math.inf,
    "negative": -7,
    "bool": True,
    "null": None,
    "missing": KeyError,  # marker: the key is deleted
}
# (key, mutation) pairs a loader may accept: an optional key left out falls back to a
# default, an index may be any integer and a null mask path means "no mask".
_MAY_PASS = {(k, m) for k in _NUMERIC + ("fg_mask_path",) for m in ("missing", "null")}
_MAY_PASS |= {(k, m) for k in ("timestep_index", "camera_index") for m in ("negative", "bool")}
_MAY_PASS |= {("cx", "negative"), ("cy", "negative")}  # a principal point may lie off the image
_MAY_PASS |= {("camera_angle_x", m) for m in _VALUES}  # fl_x/fl_y are listed too and win


@pytest.mark.parametrize("split", ["train", "val", "test"])
@pytest.mark.parametrize("mutation", sorted(_VALUES))
@pytest.mark.parametrize("key", _FRAME_KEYS)
def test_frame_key(copy: Path, split: str, key: str, mutation: str):
    path, top = frames_json(copy, split)
    for frame in top["frames"]:  # every frame, so no default fills the gap from another
        if _VALUES[mutation] is KeyError:
            frame.pop(key, None)
        else:
            frame[key] = _VALUES[mutation]
    path.write_text(json.dumps(top))
    try:
        validate(copy)
    except AvatarkitError as exc:
        message = str(exc).strip()
        assert message and "\n" not in message, message
        # The cause: the key, or a string value that names a file which is not there.
        causes = [f"'{key}'"] + ([_VALUES[mutation]] if isinstance(_VALUES[mutation], str) else [])
        assert any(c in message for c in causes), f"none of {causes} named in: {message}"
        return
    assert (key, mutation) in _MAY_PASS, f"{path}: '{key}' set to {mutation} was accepted"


_MATRICES = {
    "3x4": np.eye(4)[:3].tolist(),
    "flat16": np.eye(4).reshape(-1).tolist(),
    "4x4x1": np.eye(4)[..., None].tolist(),
    "empty": [],
    "ragged": [[1, 0, 0, 0], [0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
    "strings": [["a"] * 4] * 4,
    "nan": (np.eye(4) * math.nan).tolist(),
    "inf": np.where(np.eye(4) > 0, math.inf, 0).tolist(),
    "singular": np.zeros((4, 4)).tolist(),
    "scalar": 1.0,
}


@pytest.mark.parametrize("split", ["train", "val", "test"])
@pytest.mark.parametrize("matrix", sorted(_MATRICES))
def test_transform_matrix(copy: Path, split: str, matrix: str):
    path, top = frames_json(copy, split)
    top["frames"][0]["transform_matrix"] = _MATRICES[matrix]
    path.write_text(json.dumps(top))
    expect_error(lambda: validate(copy), "transform_matrix")


_JSON_FILES = {
    "invalid_json": "{\"frames\": [",
    "zero_bytes": "",
    "binary": b"\x89PNG\r\n\x1a\n\x00\xff\xfe",
    "top_level_list": "[]",
    "frames_missing": "{}",
    "frames_not_list": '{"frames": {"a": 1}}',
    "frames_of_numbers": '{"frames": [1, 2]}',
    "frames_of_strings": '{"frames": ["images/00000_00.png"]}',
}


@pytest.mark.parametrize("split", ["train", "val", "test"])
@pytest.mark.parametrize("content", sorted(_JSON_FILES))
def test_transforms_file(copy: Path, split: str, content: str):
    path = copy / f"transforms_{split}.json"
    data = _JSON_FILES[content]
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    expect_error(lambda: validate(copy), path.name)


def test_empty_train_frames(copy: Path):
    path, top = frames_json(copy, "train")
    top["frames"] = []
    path.write_text(json.dumps(top))
    expect_error(lambda: validate(copy), "train")


def test_mixed_flame_and_smpl_frames(copy: Path):
    path, top = frames_json(copy, "train")
    top["frames"][1]["smpl_param_path"] = top["frames"][1].pop("flame_param_path")
    path.write_text(json.dumps(top))
    expect_error(lambda: validate(copy), "smpl_param_path")


@given(st.recursive(st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=8),
                    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4),
                    max_leaves=12))  # fmt: skip
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_random_frame_values(copy: Path, value: Any):
    """Any json value in any frame key is either accepted or refused with AvatarkitError."""
    path, top = frames_json(copy, "train")
    original = path.read_text()
    for key in _FRAME_KEYS:
        top["frames"][0][key] = value
    path.write_text(json.dumps(top))
    try:
        validate(copy)
    except AvatarkitError:
        pass
    finally:
        path.write_text(original)


# ---------------------------------------------------------------------------------------
# Dataset: per-timestep FLAME parameters.

_NPZ_KEYS = ("translation", "rotation", "neck_pose", "jaw_pose", "eyes_pose", "shape", "expr")
_OPTIONAL_NPZ = {"neck_pose", "jaw_pose", "eyes_pose", "shape"}  # zeros, or the canonical shape


def _npz_damage(value: np.ndarray, how: str) -> np.ndarray | None:
    if how == "wrong_shape":
        return np.zeros((3, value.size + 1), np.float32)
    if how == "nan":
        return np.full_like(value, np.nan, dtype=np.float32)
    if how == "inf":
        return np.full_like(value, np.inf, dtype=np.float32)
    if how == "string":
        return np.full(value.shape, "abc")
    if how == "empty":
        return np.zeros((0,), np.float32)
    return None  # "missing"


@pytest.mark.parametrize("how", ["missing", "wrong_shape", "nan", "inf", "string", "empty"])
@pytest.mark.parametrize("key", _NPZ_KEYS)
def test_flame_param_key(copy: Path, key: str, how: str):
    path = first_listed(copy, "train", "flame_param_path")
    data = dict(np.load(path))
    new = _npz_damage(data[key], how)
    if new is None:
        del data[key]
    else:
        data[key] = new
    np.savez(path, **data)
    if how == "missing" and key in _OPTIONAL_NPZ:
        validate(copy)  # the documented fallback
        return
    expect_error(lambda: validate(copy), path.name)


_FILE_DAMAGE = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]),
    "not_a_zip": lambda p: p.write_bytes(b"not a zip archive\n" * 10),
    "zero_bytes": lambda p: p.write_bytes(b""),
    "missing": lambda p: p.unlink(),
    "directory": lambda p: (p.unlink(), p.mkdir()),
    "pickled_object_array": lambda p: np.savez(p, **{**dict(np.load(p)), "expr": np.array([{"a": 1}], object)}),
}


@pytest.mark.parametrize("damage", sorted(_FILE_DAMAGE))
@pytest.mark.parametrize("which", ["train", "test", "canonical"])
def test_damaged_param_file(copy: Path, which: str, damage: str):
    if which == "canonical":
        path = copy / "canonical_flame_param.npz"
        for npz in (copy / "flame_param").glob("*.npz"):  # so the canonical file is read
            np.savez(npz, **{k: v for k, v in np.load(npz).items() if k != "shape"})
        if damage in ("missing",):
            _FILE_DAMAGE[damage](path)
            expect_error(lambda: validate(copy), "shape")
            return
    else:
        path = first_listed(copy, which, "flame_param_path")
    _FILE_DAMAGE[damage](path)
    expect_error(lambda: validate(copy), path.name)


# ---------------------------------------------------------------------------------------
# Dataset: the root folder.


@pytest.mark.parametrize("root", ["missing", "file", "empty_dir", "empty_string"])
def test_bad_root(tmp_path: Path, root: str):
    path = tmp_path / "root"
    if root == "file":
        path.write_text("x")
    elif root == "empty_dir":
        path.mkdir()
    expect_error(lambda: validate("" if root == "empty_string" else path), "transforms_train.json")


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files whatever their mode")
@pytest.mark.parametrize("key", ["file_path", "fg_mask_path", "flame_param_path"])
def test_unreadable_file(copy: Path, key: str):
    target = first_listed(copy, "train", key)
    target.chmod(0)
    expect_error(lambda: validate(copy), target.name)


# ---------------------------------------------------------------------------------------
# Body-model files.

_MODEL_KEYS = ("v_template", "f", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table")
_FLOAT_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights")


@pytest.fixture(scope="session")
def model_arrays(tmp_path_factory) -> dict[str, dict[str, np.ndarray]]:
    """The arrays of valid procedural FLAME and SMPL files, as plain numpy."""
    from avatarkit.body_models.files import write_flame, write_smpl

    folder = tmp_path_factory.mktemp("models")
    # Few blendshapes: each case writes its own copy, and the full FLAME space is 39 MB.
    paths = {"flame": write_flame(folder / "flame.npz", fmt="npz", num_betas=8, num_expression=4),
             "smpl": write_smpl(folder / "smpl.npz", fmt="npz", num_betas=4)}
    return {kind: dict(np.load(p)) for kind, p in paths.items()}


def _write_model(arrays: dict[str, Any], path: Path) -> Path:
    from avatarkit.safe_io.pickles import dump_pickle

    if path.suffix == ".pkl":
        # Official pickles hold the blend-skinning style as a plain string, not an array.
        dump_pickle({k: (v.item() if v.dtype.kind == "U" and v.ndim == 0 else v) for k, v in arrays.items()}, path)
    else:
        np.savez(path, **arrays)
    return path


def build_model(kind: str, path: Path):
    from avatarkit.body_models import build

    return build(kind, model_path=str(path))


def _model_damage(arrays: dict[str, np.ndarray], key: str, how: str) -> dict[str, np.ndarray]:
    arrays = dict(arrays)
    value = arrays[key]
    if how == "missing":
        del arrays[key]
    elif how == "wrong_shape":
        arrays[key] = value.reshape(-1)[: max(1, value.size // 2)]
    elif how == "extra_dim":
        arrays[key] = value[None]
    elif how == "nan":
        arrays[key] = np.where(np.arange(value.size).reshape(value.shape) == 0, np.nan, value)
    elif how == "inf":
        arrays[key] = np.where(np.arange(value.size).reshape(value.shape) == 0, np.inf, value)
    elif how == "string":
        arrays[key] = np.full(value.shape, "x")
    elif how == "out_of_range":  # a face corner past the vertex count, a parent past the joints
        arrays[key] = value.copy()
        arrays[key][0, -1] = 10**6
    return arrays


_MODEL_CASES = [(k, h) for k in _MODEL_KEYS for h in ("missing", "wrong_shape", "extra_dim", "string")]
_MODEL_CASES += [(k, h) for k in _FLOAT_KEYS for h in ("nan", "inf")]
_MODEL_CASES += [("f", "out_of_range"), ("kintree_table", "out_of_range")]


@pytest.mark.parametrize("fmt", ["npz", "pkl"])
@pytest.mark.parametrize("kind", ["flame", "smpl"])
@pytest.mark.parametrize("key,how", _MODEL_CASES)
def test_model_file_key(model_arrays, tmp_path: Path, kind: str, fmt: str, key: str, how: str):
    path = _write_model(_model_damage(model_arrays[kind], key, how), tmp_path / f"model.{fmt}")
    expect_error(lambda: build_model(kind, path), path.name, key)


class _RunsCode:
    """Unpickling this calls ``marker.touch()``: a file that runs code when loaded."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


class _RunsShell:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


_WHOLE_FILE = ["truncated", "not_a_pickle", "zero_bytes", "reduce_touch", "reduce_system", "reduce_nested",
               "not_a_dict", "txt_extension", "no_extension", "missing", "empty_folder"]  # fmt: skip


@pytest.mark.parametrize("fmt", ["npz", "pkl"])
@pytest.mark.parametrize("kind", ["flame", "smpl"])
@pytest.mark.parametrize("damage", _WHOLE_FILE)
def test_model_file(model_arrays, tmp_path: Path, kind: str, fmt: str, damage: str):
    marker = tmp_path / "code_ran"
    path = _write_model(model_arrays[kind], tmp_path / f"model.{fmt}")
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    elif damage == "not_a_pickle":
        path.write_bytes(b"definitely not a pickle\n" * 4)
    elif damage == "zero_bytes":
        path.write_bytes(b"")
    elif damage.startswith("reduce"):
        payload = {"reduce_touch": _RunsCode(marker), "reduce_system": _RunsShell(marker),
                   "reduce_nested": {**{k: np.zeros(1) for k in _MODEL_KEYS}, "evil": [_RunsCode(marker)]}}[damage]  # fmt: skip
        path = path.with_suffix(".pkl")
        path.write_bytes(pickle.dumps(payload, protocol=2))
    elif damage == "not_a_dict":
        path = path.with_suffix(".pkl")
        path.write_bytes(pickle.dumps([1, 2, 3], protocol=2))
    elif damage in ("txt_extension", "no_extension"):
        path = path.rename(path.with_suffix(".txt" if damage == "txt_extension" else ""))
    elif damage == "missing":
        path.unlink()
    elif damage == "empty_folder":
        path.unlink()
        path = tmp_path
    expect_error(lambda: build_model(kind, path), str(path))
    assert not marker.exists(), "a model file ran code while it was loaded"


# ---------------------------------------------------------------------------------------
# Checkpoints.


class _CheckpointPayload:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


_CHECKPOINTS = {
    "truncated": lambda p, m: p.write_bytes(_valid_checkpoint_bytes(p)[:100]),
    "random_bytes": lambda p, m: p.write_bytes(np.random.default_rng(0).bytes(4096)),
    "zero_bytes": lambda p, m: p.write_bytes(b""),
    "code_object": lambda p, m: torch.save({"step": 1, "x": _CheckpointPayload(m)}, p),
    "code_top_level": lambda p, m: torch.save(_CheckpointPayload(m), p),
    "plain_pickle_payload": lambda p, m: p.write_bytes(pickle.dumps(_CheckpointPayload(m))),
    "not_a_dict": lambda p, m: torch.save([torch.zeros(2)], p),
    "fitted_not_a_bool": lambda p, m: torch.save({"step": 0, "fitted": "no"}, p),
    "a_tensor": lambda p, m: torch.save(torch.zeros(3), p),
    "missing": lambda p, m: None,
    "directory": lambda p, m: p.mkdir(),
}


def _valid_checkpoint_bytes(path: Path) -> bytes:
    torch.save({"step": 3, "gaussians": {"params": {"means": torch.zeros(5, 3)}}}, path)
    return path.read_bytes()


@pytest.mark.parametrize("damage", sorted(_CHECKPOINTS))
def test_checkpoint(tmp_path: Path, damage: str):
    from avatarkit.avatar import checkpoint

    path, marker = tmp_path / "step-000003.pt", tmp_path / "code_ran"
    _CHECKPOINTS[damage](path, marker)
    expect_error(lambda: checkpoint.load(path), path.name)
    assert not marker.exists(), "a checkpoint ran code while it was loaded"


# ---------------------------------------------------------------------------------------
# Run configs, in-process: composition (Hydra's own errors) and the trainer's checks.


def _hydra_errors() -> tuple[type[BaseException], ...]:
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    return HydraException, OmegaConfBaseException


_COMPOSE_ERRORS = [
    "bogus=1", "train.bogus=1", "lr.bogus=1", "loss.bogus=1", "schedule.bogus=1", "render.bogus=1",
    "method=nope", "body_model=nope", "deformer=nope", "densifier=nope", "rasterizer=nope", "data=nope",
    "debug=nope", "train.iterations=[", "train..iterations=1", "train.iterations", "train.iterations=}",
    "~train=1", "+seed=1", "++data=1", "train.iterations=${oops}",
]  # fmt: skip


@pytest.mark.parametrize("override", _COMPOSE_ERRORS)
def test_compose_error(override: str):
    with pytest.raises(_hydra_errors()):
        cfg = compose_run([*FAST, override])
        _trainer(cfg)  # interpolations resolve late; the trainer must refuse what is left


def _trainer(cfg: dict[str, Any], run_dir: Path | None = None):
    from avatarkit.commands.train import check_config
    from avatarkit.engine.trainer import Trainer

    check_config(cfg)
    return Trainer(cfg, run_dir or Path("/nonexistent/run"))


_TRAINER_ERRORS = {
    "deformer.name=nope": "nope",
    "densifier.name=nope": "nope",
    "rasterizer.name=nope": "nope",
    "body_model.name=nope": "nope",
    "data.name=nope": "nope",
    "+deformer.bogus=1": "bogus",
    "+densifier.bogus=1": "bogus",
    "+rasterizer.bogus=1": "bogus",
    "+body_model.bogus=1": "bogus",
    "+data.bogus=1": "bogus",
    "+train.bogus=1": "bogus",
    "+lr.bogus=1": "bogus",
    "+loss.bogus=1": "bogus",
    "+schedule.bogus=1": "bogus",
    "+bogus=1": "bogus",
    "train.iterations=abc": "train.iterations",
    "train.iterations=-5": "train.iterations",
    "train.iterations=1.5": "train.iterations",
    "train.image_scale=-1": "train.image_scale",
    "train.image_scale=0": "train.image_scale",
    "train.image_scale=abc": "train.image_scale",
    "train.sh_degree=9": "train.sh_degree",
    "train.sh_degree=x": "train.sh_degree",
    "train.log_every=0": "train.log_every",
    "train.preview_every=-1": "train.preview_every",
    "train.checkpoint_every=-1": "train.checkpoint_every",
    "train.checkpoint_every=0": "train.checkpoint_every",
    "train.on_nonfinite=maybe": "train.on_nonfinite",
    "train.rollback_lr_factor=2": "train.rollback_lr_factor",
    "seed=x": "seed",
    "seed=1.5": "seed",
    "data=nersemble data.root=": "data.root",
    "data=nersemble data.root=/missing": "/missing",
    "data.resolution=0": "data.resolution",
    "data.resolution=abc": "data.resolution",
    "data.kind=dragon": "data.kind",
    "data.n_frames=0": "data.n_frames",
    "data.n_cameras=-1": "data.n_cameras",
    "data.background=[1,2]": "background",
    "body_model.model_path=/missing/model.pkl": "/missing/model.pkl",
}
# Sizes that only a memory estimate can refuse; tried in a memory-capped child process only.
_ABSURD = {"deformer.gaussians_per_face=1000000000": "gaussians_per_face", "data.resolution=100000": "data.resolution"}


@pytest.mark.parametrize("override", sorted(_TRAINER_ERRORS))
def test_trainer_refuses(override: str, tmp_path: Path):
    fast = [o for o in FAST if not o.startswith("data.")] if "nersemble" in override else FAST
    cfg = compose_run([*fast, *override.split()])
    expect_error(lambda: _trainer(cfg, tmp_path / "run"), _TRAINER_ERRORS[override])
    assert not (tmp_path / "run").exists(), "a refused config left a run folder"


def _limit_memory() -> None:
    """Caps a child's address space so that a size that slips through cannot take the machine."""
    resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))


_PROBE = """
import sys
from pathlib import Path
sys.path.insert(0, "tests")
from builders import FAST, compose_run
from avatarkit.commands.train import check_config
from avatarkit.engine.trainer import Trainer
from avatarkit.errors import AvatarkitError
import resource
cfg = compose_run([*FAST, sys.argv[1]])
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
try:
    check_config(cfg)
    Trainer(cfg, Path("/nonexistent/run"))
except AvatarkitError as exc:
    print(f"{exc}\t{(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024}")
    sys.exit(0)
sys.exit(1)
"""


@pytest.mark.parametrize("override", sorted(_ABSURD))
def test_absurd_size_refused_before_allocating(override: str):
    # Probed in a memory-capped child: a size that slipped through would allocate here.
    result = subprocess.run([sys.executable, "-c", _PROBE, override], cwd=REPO, preexec_fn=_limit_memory,
                            capture_output=True, text=True, timeout=120)  # fmt: skip
    assert result.returncode == 0, f"not refused with an AvatarkitError: {result.stdout}{result.stderr[-2000:]}"
    message, grew_mb = result.stdout.strip().rsplit("\t", 1)
    assert "\n" not in message and _ABSURD[override] in message, message
    # Setting up (dataset, body model) takes ~160 MB; either size would need terabytes.
    assert float(grew_mb) < 1024, f"peak RSS grew by {grew_mb} MB before the refusal"


# ---------------------------------------------------------------------------------------
# The command line, a representative subset in subprocesses.


def _cli_cases(tmp: Path, subject: Path) -> dict[str, tuple[list[str], str]]:
    """Each case's command line and what its one line must name."""
    broken = Path(shutil.copytree(subject, tmp / "broken", ignore=shutil.ignore_patterns("body_model")))
    first_listed(broken, "train", "file_path").write_bytes(b"\x89PNG\r\n")
    bad_model = tmp / "evil.pkl"
    bad_model.write_bytes(pickle.dumps(_RunsShell(tmp / "code_ran"), protocol=2))
    no_ckpt = tmp / "run_without_checkpoints"
    no_ckpt.mkdir()
    (no_ckpt / "config.yaml").write_text(yaml_dump(compose_run(["debug=tiny", "data=nersemble", f"data.root={subject}"])))
    bad_ckpt = Path(shutil.copytree(no_ckpt, tmp / "run_with_bad_checkpoint"))
    (bad_ckpt / "checkpoints").mkdir()
    (bad_ckpt / "checkpoints" / "step-000004.pt").write_bytes(b"garbage")
    image = first_listed(broken, "train", "file_path")
    return {
        "unknown_key": (["train", *FAST, "bogus=1"], "bogus"),
        "unknown_method": (["train", "method=nope"], "method/nope"),
        "unknown_rasterizer_option": (["train", *FAST, "rasterizer=nope"], "rasterizer/nope"),
        "unknown_deformer_name": (["train", *FAST, "deformer.name=nope"], "nope"),
        "unknown_deformer_key": (["train", *FAST, "+deformer.bogus=1"], "bogus"),
        "unknown_train_key": (["train", *FAST, "+train.bogus=1"], "bogus"),
        "iterations_not_int": (["train", *FAST, "train.iterations=abc"], "train.iterations"),
        "negative_image_scale": (["train", *FAST, "train.image_scale=-1"], "train.image_scale"),
        "seed_not_int": (["train", *FAST, "seed=x"], "seed"),
        "on_nonfinite_unknown": (["train", *FAST, "train.on_nonfinite=maybe"], "train.on_nonfinite"),
        "malformed_override": (["train", *FAST, "train.iterations=["], "train.iterations=["),
        "nersemble_missing_root": (["train", "debug=tiny", "data=nersemble", "data.root=/missing"], "/missing"),
        "nersemble_broken_image": (["train", "debug=tiny", "data=nersemble", f"data.root={broken}"], str(image)),
        "model_file_runs_code": (["train", *FAST, f"body_model.model_path={bad_model}"], str(bad_model)),
        "unknown_body_model_option": (["train", *FAST, "body_model=nope"], "body_model/nope"),
        "eval_missing_run": (["eval", "run=/missing"], "/missing"),
        "export_without_checkpoints": (["export", f"run={no_ckpt}"], str(no_ckpt)),
        "eval_bad_checkpoint": (["eval", f"run={bad_ckpt}"], "step-000004.pt"),
        "synth_unknown_kind": (["synth", "kind=dragon", f"out={tmp / 'synth_out'}"], "dragon"),
        "list_with_arguments": (["list", "extra"], "extra"),
        "unknown_command": (["frobnicate"], "frobnicate"),
    }


def yaml_dump(cfg: dict[str, Any]) -> str:
    import yaml

    return yaml.safe_dump(cfg, sort_keys=False)


_CLI_NAMES = ["unknown_key", "unknown_method", "unknown_rasterizer_option", "unknown_deformer_name",
              "unknown_deformer_key", "unknown_train_key", "iterations_not_int", "negative_image_scale",
              "seed_not_int", "on_nonfinite_unknown", "malformed_override", "nersemble_missing_root",
              "nersemble_broken_image", "model_file_runs_code", "unknown_body_model_option", "eval_missing_run",
              "export_without_checkpoints", "eval_bad_checkpoint", "synth_unknown_kind",
              "list_with_arguments", "unknown_command"]  # fmt: skip


@pytest.mark.parametrize("case", _CLI_NAMES)
def test_cli_reports_one_line(case: str, subject: Path, tmp_path: Path):
    args, cause = _cli_cases(tmp_path, subject)[case]
    env = {k: v for k, v in os.environ.items() if k not in ("HYDRA_FULL_ERROR", "AVATARKIT_DEBUG")}
    result = subprocess.run([sys.executable, "-m", "avatarkit", *args], cwd=tmp_path, env=env, capture_output=True,
                            text=True, timeout=120, preexec_fn=_limit_memory)  # fmt: skip
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode != 0, result.stdout + result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    assert len(lines) == 1, result.stderr
    assert cause in lines[0], f"{cause!r} not named in: {lines[0]}"
    assert not (tmp_path / "code_ran").exists(), "a model file ran code"
    outputs = tmp_path / "outputs"
    left = [p for p in outputs.rglob("*") if p.is_file()] if outputs.exists() else []
    assert not left, f"refused run left files behind: {left}"
