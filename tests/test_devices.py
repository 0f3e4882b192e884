"""The ``device`` setting without a GPU: names and refusals, GPU claims of parallel jobs
(pretend GPUs, real flocks), the sweep launchers' composed keys, moving nested tensors."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

import avatarkit.conf  # noqa: F401  (stores the components' default nodes before Hydra composes)
from avatarkit import devices
from avatarkit.devices import claim_gpu, resolve_device, to_device, to_host
from avatarkit.errors import AvatarkitError


@pytest.fixture
def two_gpus(monkeypatch, tmp_path):
    """PyTorch pretends to see two GPUs; claims go to a fresh cache; returns set_device's calls."""
    current = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    monkeypatch.setattr(torch.cuda, "set_device", current.append)
    monkeypatch.setenv("AVATARKIT_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(devices, "_claim", None)
    yield current
    if devices._claim is not None:
        devices._claim.lock.close()


def test_names_resolve():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" cpu ") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the machine without CUDA")
def test_auto_is_the_cpu_without_cuda():
    assert resolve_device("auto") == torch.device("cpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the machine without CUDA")
@pytest.mark.parametrize("spec", ["cuda", "cuda:1"])
def test_cuda_without_cuda_is_refused(spec):
    with pytest.raises(AvatarkitError, match=f"device={spec}: no CUDA device is visible"):
        resolve_device(spec)


@pytest.mark.parametrize("spec", ["gpu", "cuda:x", ""])
def test_unknown_names_are_refused_with_the_choices(spec):
    with pytest.raises(AvatarkitError) as err:
        resolve_device(spec)
    assert f"device={spec!r}" in str(err.value) and devices.CHOICES in str(err.value)


def test_a_gpu_beyond_the_count_is_refused(two_gpus):
    with pytest.raises(AvatarkitError, match=r"device=cuda:2: PyTorch sees 2 CUDA device\(s\)"):
        resolve_device("cuda:2")
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    assert devices._claim is None  # an explicit GPU claims nothing


def test_auto_claims_a_distinct_gpu_per_process(two_gpus):
    first = resolve_device("auto")
    assert first == torch.device("cuda", 0) and two_gpus == [0]
    assert resolve_device("auto") == first  # the same process keeps its GPU
    held = devices._claim
    # A second process: flock is per open file description, so the second claimant's own
    # open() conflicts with the first's lock as another process's would.
    devices._claim = None
    try:
        assert resolve_device("auto") == torch.device("cuda", 1) and two_gpus[-1] == 1
    finally:
        held.lock.close()


def test_one_gpu_claims_nothing(two_gpus, monkeypatch):
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert resolve_device("auto") == torch.device("cuda", 0)
    assert devices._claim is None and two_gpus == []


def test_claims_take_the_first_free_gpu(tmp_path):
    claims = [claim_gpu(3, tmp_path) for _ in range(3)]
    assert [c.index for c in claims] == [0, 1, 2]
    assert (tmp_path / "1.lock").read_text().strip() == str(os.getpid())
    claims[1].lock.close()  # what a holder's exit does
    again = claim_gpu(3, tmp_path)
    assert again.index == 1
    for claim in (claims[0], claims[2], again):
        claim.lock.close()


def test_a_claim_held_by_another_process_is_skipped_until_it_exits(tmp_path):
    holder = subprocess.Popen(
        [sys.executable, "-c", "import fcntl, sys; f = open(sys.argv[1], 'a'); fcntl.flock(f, fcntl.LOCK_EX); "
                               "print('held', flush=True); sys.stdin.read()", str(tmp_path / "0.lock")],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        claim = claim_gpu(2, tmp_path)
        assert claim.index == 1
        claim.lock.close()
    finally:
        holder.stdin.close()
        holder.wait(timeout=10)
    claim = claim_gpu(2, tmp_path)  # its exit released the lock
    assert claim.index == 0
    claim.lock.close()


def test_when_every_gpu_is_claimed_it_waits_and_says_so_once(tmp_path, capsys):
    held = [claim_gpu(2, tmp_path) for _ in range(2)]
    start = time.monotonic()
    with pytest.raises(AvatarkitError, match=r"every GPU \(cuda:0 \(pid \d+\), cuda:1 \(pid \d+\)\) was still claimed"):
        claim_gpu(2, tmp_path, poll_s=0.05, timeout_s=0.3)
    assert 0.3 <= time.monotonic() - start < 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and "waiting for one to be freed" in lines[0] and str(tmp_path) in lines[0]
    held[0].lock.close()
    assert claim_gpu(2, tmp_path, poll_s=0.05, timeout_s=0.3).index == 0
    held[1].lock.close()


def test_the_lock_folder_is_per_host_under_the_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("AVATARKIT_CACHE", str(tmp_path))
    monkeypatch.setattr(devices.socket, "gethostname", lambda: "node7")
    assert devices.gpu_lock_dir() == tmp_path / "gpu-locks" / "node7" and (tmp_path / "gpu-locks" / "node7").is_dir()


def launcher(overrides: list[str]) -> dict:
    """``hydra.launcher`` of ``avatarkit train`` composed with ``overrides``."""
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="avatarkit.conf", version_base=None):
        cfg = compose("train", overrides=overrides, return_hydra_config=True)
    return OmegaConf.to_container(cfg.hydra.launcher, resolve=False)


def test_the_joblib_launcher_composes_one_job_per_gpu():
    conf = launcher(["hydra/launcher=joblib", "hydra.launcher.n_jobs=4"])
    assert conf["_target_"] == "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher"
    # processes, not threads: each job claims its GPU for its own process
    assert conf["n_jobs"] == 4 and conf["prefer"] == "processes" and conf["require"] is None


def test_the_slurm_launcher_composes_one_job_per_gpu():
    """docs/evaluation.md's SLURM line: every job of the sweep is its own array task on one GPU."""
    overrides = ["hydra/launcher=submitit_slurm", "hydra.launcher.gpus_per_node=1", "hydra.launcher.tasks_per_node=1",
                 "hydra.launcher.cpus_per_task=8", "hydra.launcher.mem_gb=32", "hydra.launcher.timeout_min=240",
                 "hydra.launcher.partition=gpu", "hydra.launcher.array_parallelism=16"]  # fmt: skip
    conf = launcher(overrides)
    assert conf["_target_"] == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert {k: conf[k] for k in ("gpus_per_node", "tasks_per_node", "cpus_per_task", "mem_gb", "timeout_min",
                                 "partition", "array_parallelism")} == {  # fmt: skip
        "gpus_per_node": 1, "tasks_per_node": 1, "cpus_per_task": 8, "mem_gb": 32, "timeout_min": 240,
        "partition": "gpu", "array_parallelism": 16}  # fmt: skip
    assert "gpus_per_task" in conf  # the other way to give each task one GPU
    # The project's preset keeps one task per job: a job's every task runs the same sweep job.
    preset = launcher(["hydra/launcher=slurm"])
    assert preset["_target_"] == conf["_target_"]
    assert preset["gpus_per_node"] == 1 and preset["tasks_per_node"] == 1


def test_to_device_and_to_host_keep_the_structure():
    weight = torch.ones(2, requires_grad=True)
    nested = {"a": [weight * 2, (torch.zeros(1), "name")], "b": 3}
    moved = to_device(nested, torch.device("cpu"))
    assert isinstance(moved["a"], list) and isinstance(moved["a"][1], tuple)
    assert moved["a"][1][1] == "name" and moved["b"] == 3 and moved["a"][0].requires_grad
    host = to_host(nested)
    assert isinstance(host["a"], list) and isinstance(host["a"][1], tuple) and host["b"] == 3
    assert not host["a"][0].requires_grad and host["a"][0].grad_fn is None
    assert torch.equal(host["a"][0], torch.full((2,), 2.0)) and host["a"][0].device.type == "cpu"


def test_train_on_cuda_without_a_cuda_device_says_so_in_one_line(tmp_path):
    import subprocess
    import sys

    env = {**__import__("os").environ, "CUDA_VISIBLE_DEVICES": ""}
    done = subprocess.run([sys.executable, "-m", "avatarkit", "train", "device=cuda", "debug=tiny",
                           f"hydra.run.dir={tmp_path / 'run'}"], capture_output=True, text=True, env=env)  # fmt: skip
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and "no CUDA device is visible" in lines[0], done.stderr
    assert not (tmp_path / "run").exists()


def test_gsplat_on_the_cpu_is_refused_before_the_data_is_read(tmp_path, monkeypatch):
    import builders
    from avatarkit.engine.trainer import Trainer

    cfg = builders.compose_run([*builders.FAST, "device=cpu", "rasterizer=gsplat"])
    with pytest.raises(AvatarkitError, match="rasterizer=gsplat renders CUDA tensors.*device=cpu"):
        Trainer(cfg, tmp_path)


def test_running_out_of_device_memory_in_training_names_the_settings_to_lower(tmp_path, monkeypatch):
    import builders
    from avatarkit.engine.trainer import Trainer

    trainer = Trainer(builders.compose_run([*builders.FAST, "train.iterations=2"]), tmp_path)

    def out_of_memory():
        raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB. GPU 0 has a total capacity "
                                          "of 79.1 GiB of which 1.2 GiB is free.\nSee the documentation")  # fmt: skip

    monkeypatch.setattr(trainer, "train_step", out_of_memory)
    with pytest.raises(AvatarkitError) as caught:
        trainer.fit()
    message = str(caught.value)
    assert "\n" not in message and "Tried to allocate 2.00 GiB" in message
    assert "densifier.max_gaussians" in message and "train.image_scale" in message and "train.device_images_mb" in message


def _gather_grads(repeats: int) -> list[torch.Tensor]:
    """The gradient of a 200k-row gather of face frames, ``repeats`` times from the same state."""
    gen = torch.Generator().manual_seed(0)
    frames = torch.randn(2000, 3, 3, generator=gen, requires_grad=True, device="cpu")
    index = torch.randint(2000, (200_000,), generator=gen, device="cpu")
    upstream = torch.randn(200_000, 3, 3, generator=gen, device="cpu")
    grads = []
    for _ in range(repeats):
        frames.grad = None
        (frames[index] * upstream).sum().backward()
        grads.append(frames.grad.clone())
    return grads


def test_training_steps_on_the_cpu_sum_gathers_in_one_order():
    """Advanced indexing's CPU backward adds with atomics across threads: the step's block
    must take the sorted path, or a resumed run drifts from the uninterrupted one."""
    threads = torch.get_num_threads()
    torch.set_num_threads(max(threads, 4))  # the race needs threads; on one core they interleave
    try:
        with devices.deterministic_on_cpu(torch.device("cpu")):
            assert torch.are_deterministic_algorithms_enabled()
            first, *rest = _gather_grads(8)
        assert all(torch.equal(first, g) for g in rest)
    finally:
        torch.set_num_threads(threads)
    assert not torch.are_deterministic_algorithms_enabled()  # the user's setting is back
    with devices.deterministic_on_cpu(torch.device("meta")):  # other devices: left as the user has it
        assert not torch.are_deterministic_algorithms_enabled()
