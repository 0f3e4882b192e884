"""Renders a run's held-out splits and measures them against the ground truth."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from avatarkit.data.images import write_rgba
from avatarkit.engine.avatar import LoadedRun, body_args
from avatarkit.eval import metrics

#: What the default protocol does, recorded in every results.json.
PROTOCOL = {
    "name": "full-image",
    "background": "dataset",
    "quantize": "uint8 (both images, as saved PNGs)",
    "ssim": "skimage structural_similarity, gaussian σ=1.5, population covariance, data_range 1",
    "mirrors": "GaussianAvatars (full image on the dataset background)",
}


def _rgba(rgb: np.ndarray) -> np.ndarray:
    return np.concatenate([rgb, np.ones_like(rgb[..., :1])], -1)


def evaluate_split(run: LoadedRun, split: str, max_frames: int, pred_dir: Path | None) -> dict[str, Any]:
    """PSNR and SSIM of every frame of ``split`` (the first ``max_frames`` when > 0)."""
    frames = run.data.frames(split)
    if max_frames > 0:
        frames = frames[:max_frames]
    background = torch.tensor(run.data.background, dtype=torch.float32)
    render_cfg = dict(run.cfg["render"])
    per_image: list[dict[str, Any]] = []
    render_s = 0.0
    posed = {}
    for frame in tqdm(frames, desc=f"eval {split}", dynamic_ncols=True, leave=False):
        with torch.no_grad():
            if frame.timestep not in posed:
                params = body_args(run.data.body_params(frame.timestep), torch.float32)
                posed[frame.timestep] = run.avatar.pose(params)
            t0 = time.perf_counter()
            out = run.avatar.render(run.rasterizer, posed[frame.timestep], frame, background,
                                    run.avatar.sh_degree, render_cfg)  # fmt: skip
            render_s += time.perf_counter() - t0
        pred = metrics.quantize(out.rgb.clamp(0, 1).numpy())
        gt = metrics.quantize(run.data.load(frame)[0])
        name = f"{frame.timestep:05d}_{frame.camera:02d}"
        per_image.append({"image": name, "psnr": metrics.psnr(pred, gt), "ssim": metrics.ssim(pred, gt)})
        if pred_dir is not None:
            write_rgba(pred_dir / split / "color" / f"{name}.png", _rgba(pred))
            write_rgba(pred_dir / split / "gt-color" / f"{name}.png", _rgba(gt))
            err = np.abs(pred - gt).mean(-1, keepdims=True).repeat(3, -1) * 4
            write_rgba(pred_dir / split / "error" / f"{name}.png", _rgba(err))
    summary: dict[str, Any] = {"frames": len(per_image), "per_image": per_image}
    for key in ("psnr", "ssim"):
        values = np.array([p[key] for p in per_image])
        summary[key], summary[f"{key}_std"] = float(values.mean()), float(values.std())
    summary["render_fps"] = len(per_image) / render_s if render_s else float("nan")
    return summary


def evaluate(run: LoadedRun, run_dir: Path, splits: list[str], max_frames: int, write_images: bool) -> dict[str, Any]:
    """Evaluates ``splits`` and writes ``results.json`` (+ predictions) into the run folder."""
    pred_dir = run_dir / "predictions" if write_images else None
    results = {
        "method": run.cfg.get("method_name"),
        "subject": run.cfg.get("subject"),
        "run": str(run_dir),
        "checkpoint_step": run.step,
        "protocol": PROTOCOL,
        "num_gaussians": len(run.avatar.gaussians),
        "train_time_s": _train_time(run_dir),
        "splits": {s: evaluate_split(run, s, max_frames, pred_dir) for s in splits},
    }
    tmp = run_dir / "results.json.tmp"
    tmp.write_text(json.dumps(results, indent=2))
    tmp.replace(run_dir / "results.json")
    return results


def _train_time(run_dir: Path) -> float | None:
    log = run_dir / "metrics.jsonl"
    if not log.is_file():
        return None
    lines = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    return lines[-1].get("elapsed_s") if lines else None
