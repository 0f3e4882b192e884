"""``avatarkit eval``: measure one run, or evaluate a set of runs and tabulate them.

- ``avatarkit eval run=DIR|last [protocol=gart]``: renders the val (novel view) and test
  (novel pose) splits, prints the metrics, writes the protocol's results file and
  predictions into the run folder.
- ``avatarkit eval runs='outputs/**' table=DIR``: evaluates every run below the matched
  folders whose results are missing or stale (another checkpoint, protocol, splits or
  frame count), then writes methods × subjects tables and plots into ``DIR``.
"""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf
from rich.console import Console
from rich.table import Table

from avatarkit import outputs
from avatarkit.cli import check_settings, refuse_added_keys, reports_errors
from avatarkit.commands.run_folder import RunLock
from avatarkit.avatar import checkpoint, run_config
from avatarkit.avatar.run import find_run, load_run
from avatarkit.devices import resolve_device
from avatarkit.errors import AvatarkitError
from avatarkit.safe_io import json_text
from avatarkit.eval import table as tables
from avatarkit.eval.evaluate import eval_scale, evaluate, predictions_dir, results_path
from avatarkit.eval.protocol import Protocol

SPLIT_NAMES = {"val": "novel view", "test": "novel pose", "test_tto": "novel pose + TTO", "train": "train"}


@hydra.main(version_base="1.3", config_path="pkg://avatarkit.conf", config_name="eval")
@reports_errors
def main(cfg: DictConfig) -> None:
    refuse_added_keys(cfg, "eval")
    plain = OmegaConf.to_container(cfg, resolve=True)
    check_settings(plain, integers=("max_frames",))
    protocol = Protocol.from_dict(plain["protocol"])
    if plain.get("runs"):
        aggregate(plain, protocol)
        return
    run_dir = find_run(cfg.run, cfg.outputs)
    results = evaluate_run(plain, protocol, run_dir)
    print_results(results)
    print(f"results: {results_path(run_dir, protocol.name)}")


def evaluate_run(cfg: dict[str, Any], protocol: Protocol, run_dir: Path) -> dict[str, Any]:
    """Evaluates one run while holding its ``eval.lock``, the predictions folder claimed first.

    A second eval of the same run is refused rather than racing this one for the results
    file, and the predictions folder must be new, empty or eval's own (never a link).
    """
    with RunLock(run_dir, "eval.lock", "eval"):
        pred_dir = predictions_dir(run_dir, protocol.name)
        claim = outputs.owning(pred_dir, "eval predictions", "predictions") if cfg["write_images"] else nullcontext()
        with claim:
            run = load_run(run_dir, resolve_device(cfg["device"]))
            return evaluate(run, run_dir, list(cfg["splits"]), cfg["max_frames"], cfg["write_images"], protocol,
                            cfg["lpips"], cfg["image_scale"])  # fmt: skip


def print_results(results: dict[str, Any]) -> None:
    proto = results["protocol"]
    table = Table(title=f"{results['method']} on {results['subject']} (step {results['checkpoint_step']}), "
                        f"protocol {proto['name']}")  # fmt: skip
    first = next(iter(results["splits"].values()))
    metrics = [k for k in first if k.split("_")[0] in ("psnr", "ssim", "lpips") and not k.endswith("_std")]
    for col in ("split", "frames", *[m.replace("_", " ").upper() for m in metrics], "render FPS", "Gaussians"):
        table.add_column(col, justify="right")
    for split, r in results["splits"].items():
        cells = ["–" if r.get(m) is None else f"{r[m]:.4f}" if not m.startswith("psnr") else f"{r[m]:.2f}" for m in metrics]
        fps = "–" if r["render_fps"] is None else f"{r['render_fps']:.1f}"
        table.add_row(SPLIT_NAMES.get(split, split), str(r["frames"]), *cells, fps, str(results["num_gaussians"]))
    Console().print(table)


def is_current(run_dir: Path, protocol: Protocol, splits: list[str], max_frames: int,
               image_scale: float | None = None) -> bool:  # fmt: skip
    """Whether the run's results file for ``protocol`` was measured on its newest checkpoint
    (same name, step and SHA-256), its current config.yaml and these settings."""
    path = results_path(run_dir, protocol.name)
    if not path.is_file():
        return False
    try:
        saved = json_text.load(path, "results file")
    except AvatarkitError:
        return False  # a damaged results file is measured again
    if not isinstance(saved, dict):
        return False
    ckpt = checkpoint.latest(run_dir)
    return (saved.get("checkpoint") == str(ckpt.relative_to(run_dir)) and saved.get("checkpoint_step") == checkpoint.step_of(ckpt)
            and saved.get("checkpoint_sha256") == checkpoint.sha256(ckpt)
            and saved.get("config_sha256") == run_config.sha256(run_dir)
            and saved.get("protocol") == protocol.to_dict()
            and saved.get("image_scale") == eval_scale(run_config.read(run_dir), image_scale)
            and set(splits) <= set(saved.get("splits", {})) and saved.get("max_frames") == max_frames)  # fmt: skip


def aggregate(cfg: dict[str, Any], protocol: Protocol) -> None:
    """Evaluates the runs below ``cfg['runs']`` that need it, then writes or prints the tables.

    The table folder is claimed before any run is evaluated (new, empty or eval's own).
    """
    run_dirs = tables.find_runs(cfg["runs"])
    if not run_dirs:
        raise AvatarkitError(f"runs={cfg['runs']}: no run folder (with config.yaml) below the matched paths")
    claim = outputs.owning(Path(cfg["table"]), "eval table", "table") if cfg.get("table") else nullcontext()
    with claim:
        usable = []
        for run_dir in run_dirs:
            try:
                current = is_current(run_dir, protocol, cfg["splits"], cfg["max_frames"], cfg["image_scale"])
                if not (cfg["reuse"] and current):
                    print(f"evaluating {run_dir} (protocol {protocol.name})")
                    evaluate_run(cfg, protocol, run_dir)
                usable.append(run_dir)
            except AvatarkitError as exc:  # a crashed job of a sweep must not hide the others
                print(f"skipped {run_dir}: {exc}")
        results = tables.load_results(usable)
        if not cfg.get("table"):
            print(tables.markdown(tables.aggregate(results, cfg.get("metrics"))))
            return
        files = tables.write_tables(results, Path(cfg["table"]), cfg.get("metrics"))
    print(files["md"].read_text())
    print("tables: " + ", ".join(str(p) for p in files.values()))
