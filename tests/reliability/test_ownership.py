"""Every output path owned: each place a command writes, tried from the user's side.

A case builds what a user has (a folder with their files, a sweep whose job folders
collide, an earlier capture with files added, a link where a folder should be), runs the
command, and checks the message and the user's files, byte for byte. Commands run
in-process through ``avatarkit.cli.main`` (the same Hydra app and callbacks as the shell);
the disk-full case needs a child process with a file size limit.
"""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hydra.core.global_hydra import GlobalHydra

from avatarkit.errors import AvatarkitError

from builders import FAST, compose_run

REPO = Path(__file__).resolve().parents[2]


def tree(root: Path) -> dict[str, tuple]:
    """Every path below ``root``: its kind, and a file's bytes' SHA-256 or a link's target."""
    out: dict[str, tuple] = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_symlink():
            out[rel] = ("link", os.readlink(path))
        elif path.is_dir():
            out[rel] = ("dir",)
        else:
            out[rel] = ("file", hashlib.sha256(path.read_bytes()).hexdigest())
    return out


def command(capsys, cwd: Path, *args: str) -> tuple[int, str]:
    """Runs ``avatarkit <args>`` in this process; returns the exit status and the last stderr line."""
    GlobalHydra.instance().clear()
    saved = {k: os.environ.get(k) for k in ("HYDRA_FULL_ERROR", "AVATARKIT_DEBUG")}
    os.environ.pop("HYDRA_FULL_ERROR", None)
    here = os.getcwd()
    os.chdir(cwd)
    capsys.readouterr()
    try:
        from avatarkit import cli

        cli.main(list(args))
        code = 0
    except SystemExit as exc:
        code = exc.code
    finally:
        os.chdir(here)
        GlobalHydra.instance().clear()
        for k, v in saved.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip() and "it/s" not in line]
    return code, lines[-1] if lines else ""


def refused(result: tuple[int, str], *names: str) -> str:
    code, line = result
    assert code == 2, line
    assert "Traceback" not in line
    for name in names:
        assert name in line, f"{name!r} not named in: {line}"
    return line


def user_folder(path: Path) -> Path:
    """A folder of the user's: a photo, notes, and a file named like one avatarkit writes."""
    (path / "notes").mkdir(parents=True)
    (path / "notes" / "todo.txt").write_text("keep me")
    (path / "photo.png").write_bytes(b"\x89PNG not really")
    (path / "config.yaml").write_text("mine: true\n")
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A finished run of two steps (the tiny head)."""
    from avatarkit.engine.trainer import Trainer

    run_dir = tmp_path_factory.mktemp("owned_run") / "run"
    Trainer(compose_run([*FAST, "train.iterations=2", "rasterizer=cpu"]), run_dir).fit()
    return run_dir


@pytest.fixture
def own_run(run: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(run, tmp_path / "work" / "run"))


# ---------------------------------------------------------------------------------------
# Run folders: resume, sweeps, output_subdir.


def test_resume_into_another_folder_leaves_it_alone(own_run: Path, tmp_path: Path, capsys):
    other = user_folder(tmp_path / "other_run")
    (other / ".hydra").mkdir()
    (other / ".hydra" / "config.yaml").write_text("theirs: 1\n")
    (other / "train.log").write_text("their log\n")
    before, run_before = tree(other), tree(own_run)
    line = refused(command(capsys, tmp_path, "train", f"resume={own_run}", f"hydra.run.dir={other}"),
                   str(other), f"resume={own_run}")  # fmt: skip
    assert "not empty" in line
    assert tree(other) == before and tree(own_run) == run_before


def test_resume_in_its_own_folder_keeps_its_hydra_files(own_run: Path, tmp_path: Path, capsys):
    before = {k: v for k, v in tree(own_run).items() if k.startswith(".hydra")}
    code, line = command(capsys, tmp_path, "train", f"resume={own_run}", f"hydra.run.dir={own_run}")
    assert code == 0, line  # the run had finished: nothing more to train
    assert {k: v for k, v in tree(own_run).items() if k.startswith(".hydra")} == before


@pytest.mark.parametrize("subdir, named", [("same", "jobs 0 and 1"), ("../mine", "leads outside the sweep folder"),
                                           ("{abs}", "leads outside the sweep folder")])  # fmt: skip
def test_sweep_jobs_stay_apart_and_inside_the_sweep(tmp_path: Path, capsys, subdir: str, named: str):
    mine = user_folder(tmp_path / "mine")
    before = tree(tmp_path)
    sweep = tmp_path / "sweep"
    subdir = subdir.replace("{abs}", str(mine))
    line = refused(command(capsys, tmp_path, "train", "-m", *FAST, "seed=0,1", f"hydra.sweep.dir={sweep}",
                           f"hydra.sweep.subdir={subdir}"), named)  # fmt: skip
    assert subdir in line
    assert tree(tmp_path) == before  # the sweep folder was never made


def test_a_refused_sweep_job_removes_only_its_own_folder(tmp_path: Path, capsys):
    sweep = tmp_path / "sweep"
    line = refused(command(capsys, tmp_path, "train", "-m", *FAST, "rasterizer=cpu", "train.iterations=1,abc",
                           f"hydra.sweep.dir={sweep}"), "train.iterations", "abc")  # fmt: skip
    jobs = sorted(p.name for p in sweep.iterdir() if p.is_dir())
    assert len(jobs) == 1 and jobs[0].startswith("0_"), (jobs, line)  # job 1's folder is gone, job 0's stays
    assert (sweep / jobs[0] / "checkpoints").is_dir()


def test_a_sweep_into_a_folder_with_content_is_refused(tmp_path: Path, capsys):
    sweep = user_folder(tmp_path / "sweep")
    before = tree(tmp_path)
    refused(command(capsys, tmp_path, "train", "-m", *FAST, "seed=0,1", f"hydra.sweep.dir={sweep}"), str(sweep),
            "not empty")  # fmt: skip
    assert tree(tmp_path) == before


@pytest.mark.parametrize("where", ["../notes", "/abs"])
def test_output_subdir_outside_the_run_is_refused(tmp_path: Path, capsys, where: str):
    user_folder(tmp_path / "notes")
    where = where.replace("/abs", str(tmp_path / "notes"))
    before = tree(tmp_path)
    refused(command(capsys, tmp_path, "train", *FAST, f"hydra.run.dir={tmp_path / 'run'}",
                    f"hydra.output_subdir={where}"), f"hydra.output_subdir={where}", "outside the run folder")  # fmt: skip
    assert tree(tmp_path) == before


def test_a_symlinked_run_folder_is_refused(tmp_path: Path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "empty")
    before = tree(tmp_path)
    refused(command(capsys, tmp_path, "train", *FAST, f"hydra.run.dir={tmp_path / 'link'}"), "symbolic link")
    assert tree(tmp_path) == before


# ---------------------------------------------------------------------------------------
# preprocess overwrite=true: only the files the earlier capture's manifest lists.

W, H = 64, 48


def _footage(root: Path, frames: int) -> tuple[Path, Path]:
    """Two cameras as image folders, and their calibration."""
    for c in range(2):
        (root / "raw" / f"cam{c:02d}").mkdir(parents=True, exist_ok=True)
        for t in range(frames):
            image = np.full((H, W, 3), 40 * c + 10 * t, np.uint8)
            cv2.imwrite(str(root / "raw" / f"cam{c:02d}" / f"{t:04d}.png"), image)
    K = np.array([[100.0, 0, 32.0], [0, 100.0, 24.0], [0, 0, 1]])
    w2c = np.stack([np.eye(4), np.eye(4)])
    w2c[1, 0, 3] = 0.5
    np.savez(root / "calibration.npz", names=np.array(["cam00", "cam01"]), K=np.stack([K, K]), w2c=w2c,
             dist=np.zeros((2, 4)))  # fmt: skip
    return root / "raw", root / "calibration.npz"


def test_preprocess_overwrite_keeps_the_users_files(tmp_path: Path):
    from avatarkit.outputs import MANIFEST, Manifest
    from avatarkit.preprocess import PreprocessSettings, preprocess

    raw, calibration = _footage(tmp_path, frames=4)
    out = tmp_path / "capture"
    settings = dict(input=str(raw), out=str(out), cameras=str(calibration))
    preprocess(PreprocessSettings(**settings))
    first = tree(out)
    # The user adds what preprocess asks for, and notes of their own.
    np.savez(out / "smpl_params.npz", betas=np.zeros((1, 10)))
    (out / "notes").mkdir()
    (out / "notes" / "fit.txt").write_text("tracked with my own fitter")
    added = {k: v for k, v in tree(out).items() if k not in first}
    preprocess(PreprocessSettings(**settings, every=2, overwrite=True))  # half the frames now
    after = tree(out)
    assert {k: after.get(k) for k in added} == added  # byte for byte
    assert sorted(p.name for p in (out / "images" / "cam00").iterdir()) == ["000000.png", "000001.png"]
    listed = set(Manifest.read(out).files)
    assert listed and not listed & set(added) and "images/cam00/000003.png" not in listed
    assert {k for k, v in after.items() if v[0] == "file"} == listed | {k for k, v in added.items() if v[0] == "file"} | {MANIFEST}
    # A file of the user's where the capture writes is refused before any work.
    (out / "images" / "cam00" / "mine.png").write_bytes(b"my own picture")
    before = tree(tmp_path)
    with pytest.raises(AvatarkitError) as info:
        preprocess(PreprocessSettings(**settings, overwrite=True))
    assert "images/cam00/mine.png" in str(info.value) and "not written by avatarkit preprocess" in str(info.value)
    assert tree(tmp_path) == before


def test_preprocess_overwrite_refuses_a_capture_without_its_manifest(tmp_path: Path):
    from avatarkit.preprocess import PreprocessSettings, preprocess

    raw, calibration = _footage(tmp_path, frames=1)
    old = user_folder(tmp_path / "capture")
    (old / "preprocess.json").write_text("{}")  # a capture of an avatarkit that kept no manifest
    before = tree(tmp_path)
    with pytest.raises(AvatarkitError) as info:
        preprocess(PreprocessSettings(input=str(raw), out=str(old), cameras=str(calibration), overwrite=True))
    assert str(old) in str(info.value) and "cannot tell its files from yours" in str(info.value)
    assert tree(tmp_path) == before


def test_preprocess_into_a_symlink_is_refused(tmp_path: Path):
    from avatarkit.preprocess import PreprocessSettings, preprocess

    raw, calibration = _footage(tmp_path, frames=1)
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "elsewhere")
    before = tree(tmp_path)
    with pytest.raises(AvatarkitError, match="symbolic link"):
        preprocess(PreprocessSettings(input=str(raw), out=str(tmp_path / "link"), cameras=str(calibration)))
    assert tree(tmp_path) == before


# ---------------------------------------------------------------------------------------
# render out=, export out=, eval predictions/ and table=.


def test_render_out_is_new_empty_or_renders_own(run: Path, tmp_path: Path, capsys):
    args = ["render", f"run={run}", "max_frames=2", "video=false", "png=true"]
    mine = user_folder(tmp_path / "mine")
    before = tree(tmp_path)
    refused(command(capsys, tmp_path, *args, f"out={mine}"), f"out={mine}", "not empty")
    assert tree(tmp_path) == before
    out = tmp_path / "renders"
    assert command(capsys, tmp_path, *args, f"out={out}")[0] == 0
    (out / "keep.txt").write_text("my note in the render folder")
    kept = tree(out)["keep.txt"]
    assert command(capsys, tmp_path, *args, f"out={out}")[0] == 0  # its own frames are replaced
    assert tree(out)["keep.txt"] == kept
    (out / "exr").mkdir()
    (out / "exr" / "00000.exr").write_bytes(b"the user's depth map where a frame goes")
    before = tree(tmp_path)
    refused(command(capsys, tmp_path, *args, "exr=true", f"out={out}"), str(out / "exr" / "00000.exr"),
            "not written by avatarkit render")  # fmt: skip
    assert tree(tmp_path) == before  # refused before rendering: no frame replaced
    (tmp_path / "link").symlink_to(out)
    refused(command(capsys, tmp_path, *args, f"out={tmp_path / 'link'}"), "symbolic link")


def test_export_out_never_replaces_a_users_file(run: Path, tmp_path: Path, capsys):
    mine = tmp_path / "scan.ply"
    mine.write_bytes(b"ply\nthe user's own scan\n")
    before = tree(tmp_path)
    refused(command(capsys, tmp_path, "export", f"run={run}", f"out={mine}"), str(mine), "not written by avatarkit export")
    assert tree(tmp_path) == before
    out = tmp_path / "avatar.ply"
    assert command(capsys, tmp_path, "export", f"run={run}", f"out={out}")[0] == 0
    assert command(capsys, tmp_path, "export", f"run={run}", f"out={out}")[0] == 0  # export's own file
    assert tree(tmp_path)["scan.ply"] == before["scan.ply"]
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "linked").symlink_to(tmp_path / "elsewhere")
    refused(command(capsys, tmp_path, "export", f"run={run}", f"out={tmp_path / 'linked' / 'a.ply'}"), "symbolic link")
    assert not any((tmp_path / "elsewhere").iterdir())


def _eval(run_dir: Path, **settings):
    from avatarkit.commands.eval import evaluate_run
    from avatarkit.eval.protocol import Protocol

    cfg = {"write_images": True, "device": "cpu", "splits": ["val"], "max_frames": 1, "lpips": {},
           "image_scale": None, **settings}  # fmt: skip
    return evaluate_run(cfg, Protocol(), run_dir)


@pytest.mark.parametrize("how", ["link", "link inside", "foreign"])
def test_eval_never_writes_through_a_link_or_into_a_users_folder(own_run: Path, tmp_path: Path, how: str):
    elsewhere = user_folder(tmp_path / "elsewhere")
    if how == "link":
        (own_run / "predictions").symlink_to(elsewhere)
    elif how == "link inside":
        _eval(own_run)  # eval's own predictions folder, then a link put inside it
        shutil.rmtree(own_run / "predictions" / "val")
        (own_run / "predictions" / "val").symlink_to(elsewhere)
    else:
        shutil.copytree(elsewhere, own_run / "predictions")
    before, run_before = tree(tmp_path / "elsewhere"), tree(own_run)
    with pytest.raises(AvatarkitError) as info:
        _eval(own_run)
    assert "predictions" in str(info.value)
    assert ("symbolic link" in str(info.value)) == how.startswith("link")
    assert tree(tmp_path / "elsewhere") == before and tree(own_run) == run_before


def test_concurrent_evals_of_one_run_are_refused(own_run: Path):
    from avatarkit.commands.run_folder import RunLock

    with RunLock(own_run, "eval.lock", "eval"):
        before = tree(own_run)
        with pytest.raises(AvatarkitError) as info:
            _eval(own_run)
        assert str(own_run / "eval.lock") in str(info.value) and f"eval process {os.getpid()}" in str(info.value)
        assert tree(own_run) == before
    _eval(own_run)
    assert not (own_run / "eval.lock").exists()


def test_a_table_into_a_users_folder_is_refused_before_evaluating(own_run: Path, tmp_path: Path, capsys):
    mine = user_folder(tmp_path / "tables")
    before, mine_before = tree(tmp_path), tree(mine)
    refused(command(capsys, tmp_path, "eval", f"runs={own_run}", f"table={mine}", "max_frames=1", "splits=[val]"),
            f"table={mine}")  # fmt: skip
    assert tree(tmp_path) == before  # nothing evaluated either
    for _ in range(2):  # a new folder, then eval's own
        code, line = command(capsys, tmp_path, "eval", f"runs={own_run}", f"table={tmp_path / 'new'}", "max_frames=1",
                             "splits=[val]")  # fmt: skip
        assert code == 0, line
    assert (tmp_path / "new" / "table.md").is_file() and tree(mine) == mine_before


# ---------------------------------------------------------------------------------------
# Checkpoints and runs: another config's checkpoint, a cap below the start, formats.


def test_a_checkpoint_of_another_config_is_not_this_runs(own_run: Path, tmp_path: Path, capsys):
    from avatarkit.avatar.run import load_run

    config = own_run / "config.yaml"
    config.write_text(config.read_text().replace("seed: 0", "seed: 7"))
    with pytest.raises(AvatarkitError) as info:
        load_run(own_run)
    assert "step-" in str(info.value) and str(config) in str(info.value) and "another config" in str(info.value)
    before = tree(tmp_path)
    for cmd in ("eval", "export", "render"):
        refused(command(capsys, tmp_path, cmd, f"run={own_run}"), "another config")
    assert tree(tmp_path) == before


def test_a_cap_below_the_starting_gaussians_is_refused_at_start(tmp_path: Path, capsys):
    before = tree(tmp_path)
    line = refused(command(capsys, tmp_path, "train", *FAST, "densifier.max_gaussians=10", "rasterizer=cpu",
                           f"hydra.run.dir={tmp_path / 'run'}"), "densifier.max_gaussians=10")  # fmt: skip
    assert "Gaussians the deformer starts from" in line
    assert tree(tmp_path) == before


@pytest.mark.parametrize("key", ["densifier.max_gaussians", "schedule.densify_every", "deformer.gaussians_per_face"])
def test_negative_counts_are_refused(key: str):
    from avatarkit.commands.train import check_config

    cfg = compose_run([*FAST, f"{key}=-5"])
    with pytest.raises(AvatarkitError, match=f"{key} must be ≥ 0"):
        check_config(cfg)


def test_a_checkpoint_from_a_future_format_is_refused(own_run: Path):
    from avatarkit.avatar import checkpoint

    path = checkpoint.latest(own_run)
    state = checkpoint.load(path)
    state.pop("loaded_from")
    state["format"] = "avatarkit-checkpoint-2"
    checkpoint.save(path, state)
    with pytest.raises(AvatarkitError) as info:
        checkpoint.load(path)
    assert str(path) in str(info.value) and "'avatarkit-checkpoint-2'" in str(info.value)


@pytest.fixture(scope="module")
def avatar_path(run: Path, tmp_path_factory) -> Path:
    from avatarkit.avatar.source import open_source, save_avatar

    return save_avatar(tmp_path_factory.mktemp("owned_avatar") / "a.avatar", open_source(str(run)))


@pytest.mark.parametrize("fx, named", [(0.0, "must be positive"), (-80.0, "must be positive"),
                                       (1e-3, "field of view"), (1e9, "field of view"),
                                       (float("nan"), "'cameras.train.K' holds 1 NaN/Inf")])  # fmt: skip
def test_implausible_intrinsics_in_an_avatar_file_are_refused(avatar_path: Path, tmp_path: Path, fx: float, named: str):
    from avatarkit.avatar import avatar_file

    state = torch.load(avatar_path, weights_only=True)
    state["cameras"]["train"]["K"][0, 0, 0] = fx
    path = tmp_path / "bad.avatar"
    torch.save(state, path)
    with pytest.raises(AvatarkitError) as info:
        avatar_file.read(path)
    message = str(info.value)
    assert str(path) in message and named in message
    assert fx != fx or "cameras 'train' camera 0: 'K'" in message


def test_an_avatar_without_its_body_model_digest_is_refused(avatar_path: Path, tmp_path: Path):
    from avatarkit.avatar.source import from_avatar_file

    state = torch.load(avatar_path, weights_only=True)
    state["body_model"]["sha256"] = ""
    path = tmp_path / "nodigest.avatar"
    torch.save(state, path)
    with pytest.raises(AvatarkitError) as info:
        from_avatar_file(path)
    assert str(path) in str(info.value) and "'body_model.sha256'" in str(info.value)


def test_implausible_dataset_intrinsics_are_refused(tmp_path: Path):
    import json

    from avatarkit.data.base import DATASETS
    from avatarkit.data.synth import make_subject

    root = make_subject(tmp_path / "subject", kind="head", seed=0, resolution=32, n_cameras=2, n_frames=1,
                        variant="procedural")  # fmt: skip
    path = root / "transforms_train.json"
    top = json.loads(path.read_text())
    for frame in top["frames"]:
        frame["fl_x"] = 0.01  # a focal length in metres, not pixels: 179.9° wide
    path.write_text(json.dumps(top))
    with pytest.raises(AvatarkitError) as info:
        DATASETS.build({"name": "nersemble", "root": str(root)}).validate()
    assert "field of view" in str(info.value) and "fx=0.01" in str(info.value) and ".png" in str(info.value)


# ---------------------------------------------------------------------------------------
# Messages: filesystem errors name the path and the cause.


def test_disk_full_names_the_file(tmp_path: Path):
    from avatarkit import atomic

    target = tmp_path / "out" / "table.md"
    with pytest.raises(AvatarkitError) as info:
        with atomic.replacing(target) as tmp:
            tmp.write_text("half")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # what write() raises on a full disk
    assert str(info.value) == f"disk full while writing {target}"
    assert os.listdir(tmp_path / "out") == []  # no temporary left


@pytest.mark.parametrize("code, words", [(errno.ENOSPC, "disk full while writing {p}"),
                                         (errno.EDQUOT, "disk quota exceeded while writing {p}"),
                                         (errno.EROFS, "{p}: on a read-only file system"),
                                         (errno.EACCES, "{p}: permission denied")])  # fmt: skip
def test_write_errors_are_said_in_words_on_the_command_line(tmp_path: Path, code: int, words: str):
    from avatarkit.cli import one_line

    target = tmp_path / "render" / "00000.png"
    assert one_line(OSError(code, os.strerror(code), str(target))).startswith(words.format(p=target))


CHILD = """
import resource, signal, sys, torch
from pathlib import Path
from avatarkit.errors import AvatarkitError
from avatarkit.avatar import checkpoint
from avatarkit import atomic
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails with EFBIG instead of killing the process
resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 16, 1 << 16))
out = Path(sys.argv[1])
for write in (lambda: checkpoint.save(out / "step-0000001.pt", {"x": torch.zeros(1 << 16)}),
              lambda: atomic.write_bytes(out / "big.bin", bytes(1 << 17))):
    try:
        write()
        print("written")
    except AvatarkitError as exc:
        print(exc)
"""


def test_a_file_size_limit_names_the_file_in_words(tmp_path: Path):
    (tmp_path / "keep.txt").write_text("the user's")
    result = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path)], cwd=REPO, capture_output=True, text=True,
                            timeout=300)  # fmt: skip
    lines = result.stdout.strip().splitlines()
    assert lines == [f"file size limit reached while writing {tmp_path / name} (the process may write no larger "
                     "file: ulimit -f)" for name in ("step-0000001.pt", "big.bin")], result.stderr  # fmt: skip
    assert sorted(os.listdir(tmp_path)) == ["keep.txt"]  # no torn checkpoint, no temporary


@pytest.mark.parametrize("kind", ["fifo", "dev_zero", "folder"])
def test_special_files_are_named_for_what_they_are(own_run: Path, kind: str):
    from avatarkit.avatar import avatar_file, checkpoint, run_config
    from avatarkit.safe_io.npyfiles import load_npz

    def make(path: Path) -> None:
        path.unlink() if path.exists() else None
        if kind == "fifo":
            os.mkfifo(path)
        elif kind == "dev_zero":
            path.symlink_to("/dev/zero")
        else:
            path.mkdir()

    expected = {"fifo": "is a FIFO, not a regular file", "dev_zero": "a character device (a symbolic link to /dev/zero)",
                "folder": "is a folder, not a regular file"}[kind]  # fmt: skip
    ckpt = checkpoint.latest(own_run)
    make(ckpt)
    make(own_run / "config.yaml")
    make(own_run / "x.avatar")
    make(own_run / "x.npz")
    for read, path in ((checkpoint.load, ckpt), (avatar_file.read, own_run / "x.avatar"), (load_npz, own_run / "x.npz"),
                       (lambda p: run_config.read(p.parent), own_run / "config.yaml")):  # fmt: skip
        with pytest.raises(AvatarkitError) as info:
            read(path)
        assert str(path) in str(info.value) and expected in str(info.value)


@pytest.mark.parametrize("text, named", [("[" * 5000 + "]" * 5000, "levels deep"),
                                         ('{"frames": [], "frames": [1]}', "key 'frames' appears twice")])  # fmt: skip
def test_deep_and_duplicate_json_are_named(tmp_path: Path, text: str, named: str):
    from avatarkit.data.base import DATASETS
    from avatarkit.data.synth import make_subject

    root = make_subject(tmp_path / "subject", kind="head", seed=0, resolution=32, n_cameras=2, n_frames=1,
                        variant="procedural")  # fmt: skip
    (root / "transforms_val.json").write_text(text)
    with pytest.raises(AvatarkitError) as info:
        DATASETS.build({"name": "nersemble", "root": str(root)}).frames("val")
    assert str(root / "transforms_val.json") in str(info.value) and named in str(info.value)


@pytest.mark.parametrize("cmd", ["eval", "export", "render"])
def test_unknown_added_keys_are_refused(run: Path, tmp_path: Path, capsys, cmd: str):
    refused(command(capsys, tmp_path, cmd, f"run={run}", "+max_frame=3"), "+max_frame=3", "no such setting")
