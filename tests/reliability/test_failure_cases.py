"""The twelve inputs that once lost data, trusted a size, went silently wrong or were refused.

Each is reproduced here and must now end in one line naming the cause. Cases that could
write or delete compare the directory tree before and after; cases that could allocate
run in a child process capped at 4 GB of address space and report its peak resident set
(``ru_maxrss``) before and after the load.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import resource
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from avatarkit.errors import AvatarkitError

from builders import FAST, compose_run

REPO = Path(__file__).resolve().parents[2]
#: Peak-RSS growth allowed for a refused load: the files here are kilobytes, and a size
#: that slipped through would allocate gigabytes (or die at the 4 GB cap).
RSS_SLACK_MB = 64


def tree(root: Path) -> dict[str, tuple]:
    """Every path below ``root`` with its kind, size and content hash."""
    out = {}
    for p in sorted(Path(root).rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = ("dir",) if p.is_dir() else ("file", p.stat().st_size, hashlib.sha256(p.read_bytes()).hexdigest())
    return out


def one_line(exc: BaseException, *names: str) -> str:
    message = str(exc).strip()
    assert message and "\n" not in message, message
    for name in names:
        assert name in message, f"{name!r} not named in: {message}"
    return message


def _cap_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))


_PROBE = """
import json, resource, sys
sys.path.insert(0, "tests")
{imports}
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
try:
    {call}
    error = None
except AvatarkitError as exc:
    error = str(exc)
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({{"error": error, "grew_mb": (after - before) / 1024}}))
"""


def probe(imports: str, call: str) -> dict:
    """Runs ``call`` in a memory-capped child; its error message and how much its peak RSS grew."""
    code = _PROBE.format(imports="from avatarkit.errors import AvatarkitError\n" + imports, call=call)
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300,
                            preexec_fn=_cap_memory)  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("HYDRA_FULL_ERROR", "AVATARKIT_DEBUG")}
    return subprocess.run([sys.executable, "-m", "avatarkit", *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300, preexec_fn=_cap_memory)  # fmt: skip


def cli_error(result: subprocess.CompletedProcess, *names: str) -> str:
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr and len(lines) == 1, result.stderr
    for name in names:
        assert name in lines[0], f"{name!r} not named in: {lines[0]}"
    return lines[0]


# ---------------------------------------------------------------------------------------
# Shared valid inputs.


@pytest.fixture(scope="module")
def subject(tmp_path_factory) -> Path:
    from avatarkit.data.synth import make_subject

    root = tmp_path_factory.mktemp("cases") / "subject"
    return make_subject(root, kind="head", seed=0, resolution=32, n_cameras=3, n_frames=4, variant="procedural")


@pytest.fixture
def copy(subject: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(subject, tmp_path / "subject", ignore=shutil.ignore_patterns("body_model")))


def validate(root: Path) -> None:
    from avatarkit.data.base import DATASETS

    DATASETS.build({"name": "nersemble", "root": str(root)}).validate()


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A run of two steps with a checkpoint (the tiny head)."""
    from avatarkit.engine.trainer import Trainer

    run_dir = tmp_path_factory.mktemp("cases_run") / "run"
    Trainer(compose_run([*FAST, "train.iterations=2", "rasterizer=cpu"]), run_dir).fit()
    return run_dir


@pytest.fixture(scope="module")
def avatar_state(run: Path, tmp_path_factory) -> dict:
    from avatarkit.avatar import avatar_file
    from avatarkit.avatar.source import open_source, save_avatar

    path = save_avatar(tmp_path_factory.mktemp("cases_avatar") / "a.avatar", open_source(str(run)))
    return avatar_file.read(path)


# ---------------------------------------------------------------------------------------
# 1. A refused train deleted the user's existing folder given as hydra.run.dir.


def test_refused_train_keeps_an_existing_folder(tmp_path: Path):
    user = tmp_path / "my_folder"
    (user / "notes").mkdir(parents=True)
    (user / "notes" / "todo.txt").write_text("keep me")
    (user / "config.yaml").write_text("mine: true\n")  # a name the command itself writes
    before = tree(tmp_path)
    result = cli("train", *FAST, f"hydra.run.dir={user}", "train.iterations=abc", cwd=tmp_path)
    cli_error(result, str(user), "not empty")
    assert tree(tmp_path) == before


def test_refused_train_removes_only_the_folders_it_made(tmp_path: Path):
    (tmp_path / "existing").mkdir()
    (tmp_path / "existing" / "other_run.txt").write_text("x")
    before = tree(tmp_path)
    new = tmp_path / "existing" / "made" / "here"
    result = cli("train", *FAST, f"hydra.run.dir={new}", "train.iterations=abc", cwd=tmp_path)
    cli_error(result, "train.iterations", "abc")
    assert tree(tmp_path) == before  # made/ and made/here/ are gone, existing/ stays


# ---------------------------------------------------------------------------------------
# 2. preprocess overwrite=true with out an ancestor of input deleted the raw footage.


@pytest.mark.parametrize("where", ["above", "equal", "inside"])
def test_preprocess_out_overlapping_input_is_refused(tmp_path: Path, where: str):
    from avatarkit.preprocess import PreprocessSettings, preprocess

    footage = tmp_path / "shoot" / "raw"
    footage.mkdir(parents=True)
    (footage / "cam00.mp4").write_bytes(b"footage")
    out = {"above": tmp_path / "shoot", "equal": footage, "inside": footage / "capture"}[where]
    before = tree(tmp_path)
    with pytest.raises(AvatarkitError) as info:
        preprocess(PreprocessSettings(input=str(footage), out=str(out), overwrite=True))
    one_line(info.value, f"out={out}", f"input={footage}")
    assert tree(tmp_path) == before


def test_preprocess_overwrite_replaces_only_its_own_capture(tmp_path: Path):
    from avatarkit.preprocess import PreprocessSettings, preprocess

    (tmp_path / "raw").mkdir()
    (tmp_path / "raw" / "cam00.mp4").write_bytes(b"footage")
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "holiday.jpg").write_bytes(b"jpeg")
    before = tree(tmp_path)
    with pytest.raises(AvatarkitError) as info:
        preprocess(PreprocessSettings(input=str(tmp_path / "raw"), out=str(tmp_path / "photos"), overwrite=True))
    one_line(info.value, "photos", "preprocess.json")
    assert tree(tmp_path) == before


# ---------------------------------------------------------------------------------------
# 3. An avatar file with stride-0 tensors declared 1e8 Gaussians (~24 GB on load).


def test_stride_zero_avatar_is_refused_before_allocating(avatar_state: dict, tmp_path: Path):
    state = dict(avatar_state)
    n = 10**8
    expand = lambda t: t[:1].expand(n, *t.shape[1:])  # noqa: E731 - a view: 1 stored row, n declared
    state["gaussians"] = {"params": {k: expand(v) for k, v in avatar_state["gaussians"]["params"].items()},
                          "attrs": {k: expand(v) for k, v in avatar_state["gaussians"]["attrs"].items()}}  # fmt: skip
    path = tmp_path / "stride0.avatar"
    torch.save(state, path)
    assert path.stat().st_size < 50 << 20
    out = probe("from avatarkit.avatar.source import from_avatar_file\nfrom pathlib import Path",
                f"from_avatar_file(Path({str(path)!r}))")  # fmt: skip
    assert out["error"] is not None, out
    assert str(path) in out["error"] and "overlap" in out["error"] and "gaussians.params." in out["error"], out
    assert out["grew_mb"] < RSS_SLACK_MB, out


@pytest.mark.parametrize("which", ["avatar", "checkpoint"])
def test_more_gaussians_than_the_config_allows_are_refused(avatar_state: dict, run: Path, tmp_path: Path, which: str):
    import yaml

    from avatarkit.avatar import checkpoint
    from avatarkit.avatar import avatar_file

    if which == "avatar":
        cfg = yaml.safe_load(avatar_state["config"])
        cfg["densifier"]["max_gaussians"] = 10
        path = tmp_path / "capped.avatar"
        torch.save({**avatar_state, "config": yaml.safe_dump(cfg)}, path)
        load = avatar_file.read
    else:
        run_dir = Path(shutil.copytree(run, tmp_path / "run"))
        cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
        cfg["densifier"]["max_gaussians"] = 10
        (run_dir / "config.yaml").write_text(yaml.safe_dump(cfg))
        path, load = checkpoint.latest(run_dir), checkpoint.load
    with pytest.raises(AvatarkitError) as info:
        load(path)
    one_line(info.value, str(path), "densifier.max_gaussians=10")


# ---------------------------------------------------------------------------------------
# 4. A PNG declaring 30000x30000 was decoded before the size check.


def _png_declaring(path: Path, width: int, height: int) -> None:
    """A PNG whose header declares ``width`` x ``height``, holding one row of real data."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\x00" + b"\x80" * (3 * min(width, 64)))
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


@pytest.mark.parametrize("json_size", ["listed", "not_listed"])
def test_huge_png_is_refused_from_its_header(copy: Path, json_size: str):
    path, top = copy / "transforms_train.json", json.loads((copy / "transforms_train.json").read_text())
    image = copy / top["frames"][0]["file_path"]
    _png_declaring(image, 30000, 30000)
    if json_size == "not_listed":  # then only the bound stands between the header and an allocation
        for frame in top["frames"]:
            frame.pop("w", None), frame.pop("h", None)
        top.pop("w", None), top.pop("h", None)
        path.write_text(json.dumps(top))
    out = probe("from avatarkit.data.base import DATASETS",
                f"DATASETS.build({{'name': 'nersemble', 'root': {str(copy)!r}}}).validate()")  # fmt: skip
    assert out["error"] is not None and image.name in out["error"] and "30000" in out["error"], out
    assert out["grew_mb"] < RSS_SLACK_MB, out


def test_preprocess_picture_is_refused_from_its_header(tmp_path: Path):
    """``avatarkit preprocess`` decoded its input pictures with OpenCV, which allocates up
    to 2^30 pixels from the header; it now applies the datasets' bound first."""
    image = tmp_path / "cam00" / "000000.png"
    image.parent.mkdir()
    _png_declaring(image, 30000, 30000)
    out = probe("from avatarkit.preprocess.sources import read_picture; from pathlib import Path",
                f"read_picture(Path({str(image)!r}))")  # fmt: skip
    assert out["error"] is not None and "000000.png: the header declares 30000x30000 pixels" in out["error"], out
    assert out["grew_mb"] < RSS_SLACK_MB, out


# ---------------------------------------------------------------------------------------
# 5. An npz/npy whose header declared 10^12 values was allocated.


def _npy_declaring(shape: tuple[int, ...], payload: np.ndarray) -> bytes:
    header = f"{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}"
    header += " " * (127 - 10 - len(header)) + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode() + payload.astype("<f4").tobytes()


def test_npz_header_declaring_1e12_values_is_refused(copy: Path):
    import zipfile

    top = json.loads((copy / "transforms_train.json").read_text())
    path = copy / top["frames"][0]["flame_param_path"]
    arrays = dict(np.load(path))
    with zipfile.ZipFile(path, "w") as archive:
        for key, value in arrays.items():
            buffer = io.BytesIO()
            np.save(buffer, value)
            archive.writestr(f"{key}.npy", _npy_declaring((1, 10**12), value) if key == "expr" else buffer.getvalue())
    out = probe("from avatarkit.data.base import DATASETS",
                f"DATASETS.build({{'name': 'nersemble', 'root': {str(copy)!r}}}).validate()")  # fmt: skip
    assert out["error"] is not None and path.name in out["error"] and "'expr'" in out["error"], out
    assert out["grew_mb"] < RSS_SLACK_MB, out


def test_npy_header_declaring_1e12_values_is_refused(tmp_path: Path):
    path = tmp_path / "mask_0000.npy"
    path.write_bytes(_npy_declaring((10**6, 10**6), np.zeros(16)))
    out = probe("from avatarkit.safe_io.npyfiles import load_npy", f"load_npy({str(path)!r})")
    assert out["error"] is not None and path.name in out["error"] and "1000000, 1000000" in out["error"], out
    assert out["grew_mb"] < RSS_SLACK_MB, out


@pytest.mark.parametrize("declared", [10**10, 10**15])
@pytest.mark.parametrize("suffix", [".npy", ".pkl"])
def test_pickle_declaring_more_bytes_than_its_file_is_refused(tmp_path: Path, declared: int, suffix: str):
    """A pickled ``annots.npy`` or a model pickle whose BINBYTES8 declares 10^15 bytes raised a
    bare MemoryError (the C unpickler allocates a declared length before reading it)."""
    pickled = b"\x80\x04\x8e" + struct.pack("<Q", declared) + b"abc."
    path = tmp_path / f"annots{suffix}"
    if suffix == ".npy":
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(header, {"descr": "|O", "fortran_order": False, "shape": ()})
        path.write_bytes(header.getvalue() + pickled)
        out = probe("from avatarkit.safe_io.npyfiles import load_npy", f"load_npy({str(path)!r})")
    else:
        path.write_bytes(pickled)
        out = probe("from avatarkit.safe_io.pickles import load_pickle", f"load_pickle({str(path)!r})")
    assert out["error"] is not None and path.name in out["error"], out
    assert f"not a whole pickle (expected {declared} bytes in a bytes8, but only 4 remain)" in out["error"], out
    assert out["grew_mb"] < RSS_SLACK_MB, out


# ---------------------------------------------------------------------------------------
# 6. A truncated JPEG was trained on (libjpeg only warned).


def test_truncated_jpeg_is_refused(copy: Path):
    path, top = copy / "transforms_train.json", json.loads((copy / "transforms_train.json").read_text())
    png = copy / top["frames"][0]["file_path"]
    jpg = png.with_suffix(".jpg")
    cv2.imwrite(str(jpg), cv2.imread(str(png)))
    top["frames"][0]["file_path"] = str(jpg.relative_to(copy))
    path.write_text(json.dumps(top))
    validate(copy)  # the intact JPEG loads
    jpg.write_bytes(jpg.read_bytes()[: jpg.stat().st_size * 2 // 3])
    with pytest.raises(AvatarkitError) as info:
        validate(copy)
    one_line(info.value, jpg.name, "truncated")


# ---------------------------------------------------------------------------------------
# 7. A sheared, non-rigid transform_matrix was accepted.


@pytest.mark.parametrize("damage", ["shear", "scale", "reflection"])
def test_non_rigid_transform_matrix_is_refused(copy: Path, damage: str):
    path, top = copy / "transforms_train.json", json.loads((copy / "transforms_train.json").read_text())
    c2w = np.asarray(top["frames"][1]["transform_matrix"])
    M = {"shear": [[1, 0.2, 0], [0, 1, 0], [0, 0, 1]], "scale": np.diag([1.1, 1, 1]), "reflection": np.diag([-1, 1, 1])}
    c2w[:3, :3] = c2w[:3, :3] @ np.asarray(M[damage], np.float64)
    top["frames"][1]["transform_matrix"] = c2w.tolist()
    path.write_text(json.dumps(top))
    with pytest.raises(AvatarkitError) as info:
        validate(copy)
    one_line(info.value, str(path), "frames[1]", "'transform_matrix'")


# ---------------------------------------------------------------------------------------
# 8. An avatar with NaN parameters rendered blank frames with exit 0.


@pytest.mark.parametrize("which", ["avatar", "checkpoint"])
def test_nan_parameters_are_refused_at_load(avatar_state: dict, run: Path, tmp_path: Path, which: str):
    from avatarkit.avatar import checkpoint
    from avatarkit.avatar import avatar_file

    if which == "avatar":
        state = {**avatar_state, "gaussians": {"params": dict(avatar_state["gaussians"]["params"]),
                                               "attrs": avatar_state["gaussians"]["attrs"]}}  # fmt: skip
        load, path = avatar_file.read, tmp_path / "nan.avatar"
    else:
        state = checkpoint.load(checkpoint.latest(run))
        state.pop("loaded_from")
        load, path = checkpoint.load, tmp_path / "step-0000002.pt"
    opac = state["gaussians"]["params"]["opacities"].clone()
    opac[3] = float("nan")
    state["gaussians"]["params"]["opacities"] = opac
    torch.save(state, path)
    with pytest.raises(AvatarkitError) as info:
        load(path)
    one_line(info.value, str(path), "gaussians.params.opacities", "NaN")


# ---------------------------------------------------------------------------------------
# 9. Eval labelled results.json with a newer checkpoint than it evaluated; runs= reused it.


def test_eval_records_what_it_evaluated(run: Path, tmp_path: Path):
    from avatarkit.commands.eval import is_current
    from avatarkit.avatar import checkpoint
    from avatarkit.avatar.run import load_run
    from avatarkit.eval.evaluate import evaluate
    from avatarkit.eval.protocol import Protocol

    run_dir = Path(shutil.copytree(run, tmp_path / "run"))
    loaded = load_run(run_dir)
    evaluated = checkpoint.latest(run_dir)
    newer = run_dir / "checkpoints" / "step-0000099.pt"  # training went on while eval rendered
    state = checkpoint.load(evaluated)
    state.pop("loaded_from")
    state["step"] = 99
    checkpoint.save(newer, state)
    protocol = Protocol()
    results = evaluate(loaded, run_dir, ["val"], 1, False, protocol)
    assert results["checkpoint"] == str(evaluated.relative_to(run_dir)) and results["checkpoint_step"] == loaded.step
    assert results["checkpoint_sha256"] == checkpoint.sha256(evaluated)
    assert not is_current(run_dir, protocol, ["val"], 1)  # newer checkpoint: measured again
    newer.unlink()
    assert is_current(run_dir, protocol, ["val"], 1)
    (run_dir / "config.yaml").write_text((run_dir / "config.yaml").read_text() + "\n# edited\n")
    assert not is_current(run_dir, protocol, ["val"], 1)  # another config: measured again


# ---------------------------------------------------------------------------------------
# 10. Two trainings in one run folder interleaved their files.


def test_a_run_folder_holds_one_training(tmp_path: Path):
    from avatarkit.commands.run_folder import RunLock

    with RunLock(tmp_path):
        with pytest.raises(AvatarkitError) as info:
            RunLock(tmp_path).__enter__()
        one_line(info.value, str(tmp_path / "train.lock"), str(os.getpid()))
    assert not (tmp_path / "train.lock").exists()


def test_a_stale_lock_is_taken_over(tmp_path: Path):
    import socket

    from avatarkit.commands.run_folder import RunLock

    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    (tmp_path / "train.lock").write_text(f"{socket.gethostname()} {gone.pid}\n")
    with RunLock(tmp_path) as lock:
        assert (tmp_path / "train.lock").read_text().strip() == lock.owner
    (tmp_path / "train.lock").write_text("another-host 1\n")
    with pytest.raises(AvatarkitError) as info:
        RunLock(tmp_path).__enter__()
    one_line(info.value, "train.lock", "another-host")


def test_resuming_a_run_that_trains_is_refused(run: Path, tmp_path: Path):
    import socket

    run_dir = Path(shutil.copytree(run, tmp_path / "work" / "run"))
    (run_dir / "train.lock").write_text(f"{socket.gethostname()} {os.getppid()}\n")  # a live process
    before = tree(tmp_path / "work")
    result = cli("train", f"resume={run_dir}", cwd=tmp_path)
    cli_error(result, "train.lock", "in use")
    assert tree(tmp_path / "work") == before
    assert not (tmp_path / "outputs").exists()


# ---------------------------------------------------------------------------------------
# 11. An avatar file's method_name with ../ made export write outside the run folder.


def test_method_name_from_a_file_is_a_name(avatar_state: dict, tmp_path: Path):
    import yaml

    folder = tmp_path / "avatars"
    folder.mkdir()
    cfg = yaml.safe_load(avatar_state["config"])
    cfg["method_name"], cfg["subject"] = "../../escaped", "/etc/x"
    path = folder / "crafted.avatar"
    torch.save({**avatar_state, "config": yaml.safe_dump(cfg)}, path)
    before = tree(tmp_path)
    result = cli("export", f"run={path}", "format=avatar", cwd=folder)
    assert result.returncode == 0, result.stderr
    added = sorted(set(tree(tmp_path)) - set(before) - {"avatars/.avatarkit-outputs"})  # export's manifest
    assert len(added) == 1 and Path(added[0]).parent == Path("avatars"), added
    assert Path(added[0]).name in (folder / ".avatarkit-outputs").read_text()
    assert "/" not in Path(added[0]).name and not Path(added[0]).name.startswith("."), added


# ---------------------------------------------------------------------------------------
# 12. Legitimate model pickles written by Python 3 were refused (protocols 0-2, 5).


@pytest.mark.parametrize("protocol", [0, 2, 5])
def test_python3_model_pickles_are_accepted(tmp_path: Path, protocol: int):
    from avatarkit.body_models import build
    from avatarkit.body_models.files import write_smpl

    npz = write_smpl(tmp_path / "smpl.npz", fmt="npz", num_betas=4)
    path = tmp_path / f"smpl_p{protocol}.pkl"
    with open(path, "wb") as f:
        pickle.dump({**dict(np.load(npz)), "bs_style": b"lbs"}, f, protocol=protocol)
    ours, ref = build("smpl", model_path=str(path)).double(), build("smpl", model_path=str(npz)).double()
    betas = torch.linspace(-1, 1, 4, dtype=torch.float64)[None]
    assert torch.equal(ours(betas=betas).vertices, ref(betas=betas).vertices)


# ---------------------------------------------------------------------------------------
# Writers: whole files or none, no temporary left behind.


def test_failed_writers_leave_nothing(tmp_path: Path):
    from avatarkit import atomic
    from avatarkit.data.images import write_mask

    target = tmp_path / "out" / "file.bin"
    target.parent.mkdir()
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic.replacing(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("disk full")
    assert target.read_bytes() == b"old" and sorted(p.name for p in target.parent.iterdir()) == ["file.bin"]
    with pytest.raises(AvatarkitError):
        write_mask(tmp_path / "out" / "mask.unknown_format", np.zeros((4, 4)))
    assert sorted(p.name for p in target.parent.iterdir()) == ["file.bin"]
    with pytest.raises(RuntimeError):
        with atomic.new_folder(tmp_path / "new" / "subject") as folder:
            (folder / "half.png").write_bytes(b"x")
            raise RuntimeError("stopped")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


# ---------------------------------------------------------------------------------------
# Messages that named no cause, each reproduced: the vague text is gone, the cause named.


def test_yaml_error_names_the_file_and_line(run: Path, tmp_path: Path):
    from avatarkit.avatar import run_config

    run_dir = Path(shutil.copytree(run, tmp_path / "run"))
    (run_dir / "config.yaml").write_text("data: {name: synth\nbody_model: [\n")
    with pytest.raises(AvatarkitError) as info:
        run_config.read(run_dir)
    one_line(info.value, str(run_dir / "config.yaml"), "line")
    (run_dir / "config.yaml").write_text("5\n")  # was: 'int' object is not subscriptable
    with pytest.raises(AvatarkitError) as info:
        run_config.read(run_dir)
    assert "subscriptable" not in one_line(info.value, str(run_dir / "config.yaml"), "found int")


def laughs(levels: int) -> str:
    """YAML anchors that stand for 10**levels integers in 10 + levels lines."""
    lines = ["a0: &a0 [0, 0, 0, 0, 0, 0, 0, 0, 0, 0]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


def test_config_aliases_are_bounded_by_what_they_expand_to(run: Path, tmp_path: Path):
    """Was: `train resume=` on a config.yaml with 9 lines of anchors (10^9 values) ran 2 min 46 s
    to 4.1 GB and ended in a bare MemoryError; the config hash expanded every alias."""
    from avatarkit.avatar import run_config

    run_dir = Path(shutil.copytree(run, tmp_path / "run"))
    own = (run / "config.yaml").read_text()
    (run_dir / "config.yaml").write_text(own + "notes: &n [1, 2]\nmore_notes: *n\n")  # aliases as safe_dump writes
    cfg = run_config.read(run_dir)
    assert cfg["more_notes"] == cfg["notes"] == [1, 2]
    (run_dir / "config.yaml").write_text(laughs(7) + own)  # 10^7 values: past the bound
    with pytest.raises(AvatarkitError) as info:
        run_config.read(run_dir)
    one_line(info.value, str(run_dir / "config.yaml"), "aliases expand to more than 1,000,000")
    result = cli("train", f"resume={run_dir}", f"outputs={tmp_path / 'outputs'}", cwd=tmp_path)
    assert result.returncode != 0 and "aliases expand" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "outputs").exists()
    (run_dir / "config.yaml").write_text("a: &a [*a]\n" + own)
    with pytest.raises(AvatarkitError) as info:
        run_config.read(run_dir)
    one_line(info.value, str(run_dir / "config.yaml"), "recursive")
    (run_dir / "config.yaml").write_text("[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(AvatarkitError) as info:
        run_config.read(run_dir)
    one_line(info.value, str(run_dir / "config.yaml"), "nested deeper")


def test_avatar_file_config_aliases_are_bounded(avatar_state: dict, tmp_path: Path):
    from avatarkit.avatar import avatar_file

    path = tmp_path / "laughs.avatar"
    torch.save({**avatar_state, "config": laughs(7) + avatar_state["config"]}, path)
    with pytest.raises(AvatarkitError) as info:
        avatar_file.read(path)
    one_line(info.value, str(path), "'config'", "aliases expand")


def test_singular_camera_in_an_avatar_file_names_it(avatar_state: dict, tmp_path: Path):
    from avatarkit.avatar import avatar_file

    cams = {k: v.clone() for k, v in avatar_state["cameras"]["val"].items()}
    cams["w2c"][0] = 0.0  # was: Singular matrix, when rendering it
    path = tmp_path / "singular.avatar"
    torch.save({**avatar_state, "cameras": {**avatar_state["cameras"], "val": cams}}, path)
    with pytest.raises(AvatarkitError) as info:
        avatar_file.read(path)
    assert "Singular" not in one_line(info.value, str(path), "cameras 'val' camera 0", "'w2c'")


def test_non_integer_settings_name_the_setting(tmp_path: Path):
    from avatarkit.cli import check_settings
    from avatarkit.preprocess.pipeline import _read_calibration

    with pytest.raises(AvatarkitError) as info:  # was: invalid literal for int() with base 10: 'abc'
        check_settings({"pose_index": "abc"}, integers=("pose_index",))
    one_line(info.value, "pose_index", "'abc'")
    path = tmp_path / "cameras.npz"
    np.savez(path, names=np.array(["cam00"]), K=np.eye(3)[None], w2c=np.eye(4)[None], width=np.array(["wide"]),
             height=np.array([480]))  # fmt: skip
    with pytest.raises(AvatarkitError) as info:
        _read_calibration(path)
    assert "invalid literal" not in one_line(info.value, str(path), "'width'")


def test_a_render_too_large_names_the_setting():
    from avatarkit.commands.render import check_size
    from avatarkit.data.base import Frame

    frame = Frame(Path("x.png"), None, np.eye(3), np.eye(4), 512, 512, 0, 0, "val")
    for scale in (100.0, 30.0):  # over the side bound; within it but over the memory (was: Allocation failed)
        with pytest.raises(AvatarkitError) as info:
            check_size([(None, frame)], 10**7, scale, compare=False)
        one_line(info.value, "lower scale" if scale == 30.0 else "scale=100")


def test_checkpoint_refusal_drops_torchs_advice(tmp_path: Path):
    from avatarkit.avatar import checkpoint

    class RunsCode:
        def __reduce__(self):
            return (os.system, ("true",))

    path = tmp_path / "step-0000001.pt"
    torch.save({"step": 1, "payload": RunsCode()}, path)
    with pytest.raises(AvatarkitError) as info:
        checkpoint.load(path)
    message = one_line(info.value, str(path), "not allowed")
    assert "weights_only" not in message and "add_safe_globals" not in message, message


def test_torn_metrics_line_and_damaged_results_files_are_named(run: Path, tmp_path: Path):
    """Was: eval of a run killed while it logged a line ended, after rendering every frame, in
    'error: Unterminated string starting at: line 1 column 30' naming no file."""
    from avatarkit.engine.trainer import _open_log
    from avatarkit.eval.evaluate import _train_stats
    from avatarkit.eval.table import load_results

    run_dir = Path(shutil.copytree(run, tmp_path / "run"))
    log = run_dir / "metrics.jsonl"
    whole = log.read_text()
    last = whole.splitlines()[-1]
    log.write_text(whole + last[:30])  # killed while writing a line
    assert _train_stats(run_dir)["train_time_s"] == json.loads(last)["elapsed_s"]
    later = last.replace(str(json.loads(last)["elapsed_s"]), "12.5")
    with _open_log(log) as resumed:  # a resumed run ends the torn line before its own
        resumed.write(later + "\n")
    assert log.read_text().splitlines() == [*whole.splitlines(), last[:30], later]
    assert _train_stats(run_dir)["train_time_s"] == 12.5
    results = run_dir / "results_x.json"
    results.write_text('{"format": "avatarkit-res')
    with pytest.raises(AvatarkitError) as info:
        load_results([run_dir])
    one_line(info.value, str(results), "not valid JSON")
    results.write_text("[1, 2]")
    with pytest.raises(AvatarkitError) as info:
        load_results([run_dir])
    one_line(info.value, str(results), "not an avatarkit results file")
