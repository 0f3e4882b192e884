"""Renders a run's held-out splits and measures them against the ground truth under a protocol."""

from __future__ import annotations

import datetime
import json
import resource
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from avatarkit import atomic
from avatarkit.data.base import Frame
from avatarkit.data.images import read_rgb, write_mask, write_rgba
from avatarkit.avatar import checkpoint, run_config
from avatarkit.avatar.avatar import body_args, resize_image, scaled_camera
from avatarkit.avatar.body_box import box_mask
from avatarkit.avatar.run import LoadedRun
from avatarkit.devices import peak_memory_mb, to_device
from avatarkit.errors import AvatarkitError
from avatarkit.eval import metrics
from avatarkit.eval.lpips import LPIPS, load_lpips
from avatarkit.eval.protocol import Protocol
from avatarkit.eval.tto import refine_pose

RESULTS_FORMAT = "avatarkit-results-1"
DEFAULT_PROTOCOL = "nerfbaselines"
TTO_SUFFIX = "_tto"


def results_path(run_dir: Path, protocol: str) -> Path:
    """``results.json`` for the default protocol, ``results-<protocol>.json`` for the others."""
    return run_dir / ("results.json" if protocol == DEFAULT_PROTOCOL else f"results-{protocol}.json")


def predictions_dir(run_dir: Path, protocol: str) -> Path:
    return run_dir / ("predictions" if protocol == DEFAULT_PROTOCOL else f"predictions-{protocol}")


def _rgba(rgb: np.ndarray) -> np.ndarray:
    return np.concatenate([rgb, np.ones_like(rgb[..., :1])], -1)


def protocol_background(run: LoadedRun, protocol: Protocol) -> np.ndarray:
    bg = run.data.background if protocol.background == "dataset" else protocol.background
    return np.asarray(bg, np.float64)


def ground_truth(run: LoadedRun, frame: Frame, background: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """The frame's image on ``background`` and its foreground mask.

    RGBA images are recomposited from their alpha; RGB images with a mask get the
    background outside it (``rgb·m + bg·(1−m)``, as GauHuman prepares ZJU-MoCap).

    Returns:
        rgb in 0..1 [H, W, 3] float64, mask [H, W] float64 or None.
    """
    rgb, mask = run.data.load(frame)
    mask = None if mask is None else np.asarray(mask, np.float64)
    if np.allclose(background, run.data.background):
        return np.asarray(rgb, np.float64), mask
    recomposited, alpha = read_rgb(frame.image_path, tuple(background))
    if alpha is not None:
        return np.asarray(recomposited, np.float64), mask
    if mask is not None:
        return rgb * mask[..., None] + background * (1.0 - mask[..., None]), mask
    raise AvatarkitError(f"{frame.image_path}: the protocol's background {background.tolist()} differs from the "
                         f"dataset's {list(run.data.background)}, and the image has neither alpha nor a mask to "
                         f"recomposite it; use protocol.background=dataset")  # fmt: skip


def region_pair(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None, region: str, protocol: Protocol,
                where: str) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The pixels a region compares: the full images, both times the mask, or both cropped to its box."""
    if region == "full":
        return pred, gt
    if mask is None:
        raise AvatarkitError(f"{where}: protocol '{protocol.name}' region '{region}' needs a foreground mask; the frame has none")
    if region == "mask":
        return pred * mask[..., None], gt * mask[..., None]
    box = metrics.mask_bbox(mask > 0, protocol.bbox_inclusive)
    if box is None:
        raise AvatarkitError(f"{where}: protocol '{protocol.name}' region 'bbox': the foreground mask is empty")
    r0, r1, c0, c1 = box
    return pred[r0:r1, c0:c1], gt[r0:r1, c0:c1]


def measure(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None, protocol: Protocol,
            lpips: LPIPS | None, where: str = "image") -> dict[str, float | None]:  # fmt: skip
    """PSNR, SSIM and LPIPS of one image pair under ``protocol``, for every region it reports.

    Keys of the main region are ``psnr``, ``ssim``, ``lpips``; extra regions add a suffix
    (``psnr_bbox``). LPIPS is None when no weights were given or the region is smaller
    than the trunk accepts.

    Args:
        pred, gt: images in 0..1, already on the protocol's background (and quantised). [H, W, 3]
        mask: foreground coverage, or None. [H, W]
    """
    out: dict[str, float | None] = {}
    for region in protocol.regions:
        suffix = "" if region == protocol.region else f"_{region}"
        p, g = region_pair(pred, gt, mask, region, protocol, where)
        out[f"psnr{suffix}"] = metrics.psnr(p, g, protocol.psnr)
        out[f"ssim{suffix}"] = metrics.ssim(p, g, protocol.ssim)
        if protocol.lpips.net is not None:  # None where no weights were given
            out[f"lpips{suffix}"] = None if lpips is None else lpips_value(lpips, p, g, protocol.lpips.rescale)
    return out


def lpips_value(model: LPIPS, pred: np.ndarray, gt: np.ndarray, rescale: bool) -> float | None:
    if min(pred.shape[:2]) < model.min_side:
        return None
    # cpu: metrics are computed from the host's float64 images, whatever device rendered them
    x, y = (torch.as_tensor(a, dtype=torch.float32).permute(2, 0, 1)[None] for a in (pred, gt))  # [1, 3, H, W] cpu: metrics
    if rescale:
        x, y = x * 2 - 1, y * 2 - 1
    with torch.no_grad():
        return float(model(x, y)[0])


def evaluate_split(run: LoadedRun, split: str, frames: list[Frame], protocol: Protocol, lpips: LPIPS | None,
                   pred_dir: Path | None, tto: bool = False, memory: _MemoryPeak | None = None,
                   image_scale: float = 1.0) -> dict[str, Any]:  # fmt: skip
    """Metrics of every frame of a split, their means and stds, and the render speed.

    Renders and ground truth are at ``image_scale`` of the dataset's size, the ground truth
    (and its mask) area-resized as training resizes it.
    """
    background = protocol_background(run, protocol)
    device = run.avatar.device
    bg_t = torch.tensor(background, dtype=torch.float32, device=device)
    label = split + (TTO_SUFFIX if tto else "")
    per_image: list[dict[str, Any]] = []
    seconds = 0.0
    for frame in tqdm(frames, desc=f"eval {label}", dynamic_ncols=True, leave=False):
        name = f"{frame.timestep:05d}_{frame.camera:02d}"
        gt, mask = ground_truth(run, frame, background)
        if image_scale != 1.0:
            gt = resize_image(torch.from_numpy(gt), image_scale).numpy()  # cpu: the host's ground truth
            mask = None if mask is None else resize_image(torch.from_numpy(mask)[..., None], image_scale)[..., 0].numpy()  # cpu: the host's mask
        params = to_device(body_args(run.body_params(frame.timestep), torch.float32), device)
        entry: dict[str, Any] = {"image": name, "timestep": frame.timestep, "camera": frame.camera}
        if tto:
            params, curve = refine_pose(run, frame, params, torch.as_tensor(gt, dtype=torch.float32, device=device), bg_t, protocol.tto,
                                        image_scale)  # fmt: skip
            entry["tto_loss"] = [curve[0], curve[-1]] if curve else []
        with torch.no_grad():
            t0 = time.perf_counter()
            body_out = run.avatar.body(**params)
            out = run.avatar.render(run.avatar.deform(body_out), frame, bg_t, image_scale)
            seconds += time.perf_counter() - t0
        if memory is not None:
            memory.sample()
        pred = out.rgb.clamp(0, 1).double().cpu().numpy()
        if protocol.fill_outside_box:
            K = scaled_camera(frame, image_scale)[0].astype(np.float64)
            box = box_mask(body_out.vertices[0].double().cpu().numpy(), K, frame.w2c, pred.shape[1],
                                   pred.shape[0], protocol.box_margin)  # fmt: skip
            pred[~box] = background
        if protocol.quantize:
            pred, gt = metrics.quantize(pred), metrics.quantize(gt)
        entry |= measure(pred, gt, mask, protocol, lpips, where=str(frame.image_path))
        per_image.append(entry)
        if pred_dir is not None:
            write_rgba(pred_dir / label / "color" / f"{name}.png", _rgba(pred))
            write_rgba(pred_dir / label / "gt-color" / f"{name}.png", _rgba(gt))
            err = np.abs(pred - gt).mean(-1, keepdims=True).repeat(3, -1) * 4
            write_rgba(pred_dir / label / "error" / f"{name}.png", _rgba(err))
            if mask is not None:
                write_mask(pred_dir / label / "mask" / f"{name}.png", mask)
    summary: dict[str, Any] = {"frames": len(per_image)}
    keys = [k for k in per_image[0] if k.split("_")[0] in ("psnr", "ssim", "lpips")] if per_image else []
    for key in keys:
        values = [p[key] for p in per_image]
        if any(v is None for v in values):
            summary[key] = summary[f"{key}_std"] = None
            continue
        summary[key], summary[f"{key}_std"] = float(np.mean(values)), float(np.std(values))
    summary["render_s"] = seconds  # pose + rasterize, no I/O
    summary["render_fps"] = len(per_image) / seconds if seconds else None
    if tto:
        summary["tto"] = protocol.to_dict()["tto"]
    summary["per_image"] = per_image
    return summary


def evaluate(run: LoadedRun, run_dir: Path, splits: list[str], max_frames: int, write_images: bool,
             protocol: Protocol | None = None, lpips_weights: dict[str, str | None] | None = None,
             image_scale: float | None = None) -> dict[str, Any]:  # fmt: skip
    """Evaluates ``splits`` and writes the protocol's results file (+ predictions) into the run folder.

    Args:
        run: the loaded run.
        run_dir: its folder.
        splits: e.g. ["val", "test"]; with test-time refinement its splits are also reported
            refined, as ``<split>_tto``.
        max_frames: the first this many frames of each split (0: all).
        write_images: also write ``predictions[-<protocol>]/<split>/{color,gt-color,error,mask}/``.
        protocol: how to measure (None: nerfbaselines' default protocol).
        lpips_weights: paths ``alex``, ``vgg`` (trunks) and ``heads``; None entries are looked
            up in the environment (see :func:`avatarkit.eval.lpips.load_lpips`).
        image_scale: images at this fraction of the dataset's size (None: the run's
            ``train.image_scale``, the resolution it was trained at, as the papers evaluate).

    Returns:
        What results.json holds.
    """
    protocol = protocol or Protocol()
    scale = eval_scale(run.cfg, image_scale)
    weights = lpips_weights or {}
    lpips, lpips_record = None, {"net": None, "skipped": "the protocol has no LPIPS"}
    if protocol.lpips.net is not None:
        lpips, lpips_record = load_lpips(protocol.lpips.net, weights.get(protocol.lpips.net), weights.get("heads"))
        if lpips is None:
            print(lpips_record["skipped"])
    pred_dir = predictions_dir(run_dir, protocol.name) if write_images else None
    memory = _MemoryPeak(run.avatar.device)
    _warm_up(run, splits)
    results_splits: dict[str, Any] = {}
    for split in splits:
        frames = run.frames(split)
        frames = frames[:max_frames] if max_frames > 0 else frames
        results_splits[split] = evaluate_split(run, split, frames, protocol, lpips, pred_dir, memory=memory,
                                               image_scale=scale)  # fmt: skip
        if protocol.tto.enabled and split in protocol.tto.splits:
            results_splits[split + TTO_SUFFIX] = evaluate_split(run, split, frames, protocol, lpips, pred_dir, tto=True,
                                                                memory=memory, image_scale=scale)  # fmt: skip
    timed = [s for s in results_splits.values() if s["render_s"]]
    record = run_record(run, run_dir)
    results = {
        "format": RESULTS_FORMAT,
        "method": run.cfg.get("method_name"),
        "subject": run.cfg.get("subject"),
        "seed": run.cfg.get("seed"),
        "run": str(run_dir),
        **record,
        "max_frames": max_frames,
        "image_scale": scale,
        "protocol": protocol.to_dict(),
        "lpips": lpips_record,
        "num_gaussians": len(run.avatar.gaussians),
        "timing": {
            **_train_stats(run_dir),
            "render_fps": sum(s["frames"] for s in timed) / sum(s["render_s"] for s in timed) if timed else None,
            "eval_peak_memory_mb": memory.peak_mb(),
            "device": str(run.avatar.device),
        },
        "created": datetime.datetime.now().isoformat(timespec="seconds"),
        "versions": _versions(),
        "splits": results_splits,
    }
    path = results_path(run_dir, protocol.name)
    atomic.write_text(path, json.dumps(results, indent=2))
    if pred_dir is not None:
        info = {k: results[k] for k in ("method", "subject", "run", "checkpoint", "protocol")}
        atomic.write_text(pred_dir / "info.json", json.dumps(info, indent=2))
    return results


def eval_scale(run_cfg: dict[str, Any], image_scale: float | None) -> float:
    """The image scale an evaluation uses: the given one, else the run's training scale."""
    scale = (run_cfg.get("train") or {}).get("image_scale", 1.0) if image_scale is None else image_scale
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0 < scale <= 16:
        raise AvatarkitError(f"image_scale must be a number in (0, 16] (null: the run's train.image_scale), got {scale!r}")
    return float(scale)


def run_record(run: LoadedRun, run_dir: Path) -> dict[str, Any]:
    """What was evaluated: the checkpoint file read (not the newest at the end), its step and
    SHA-256, and the SHA-256 of the run's config.yaml."""
    loaded = run.checkpoint or {}
    ckpt = Path(loaded["file"]) if loaded.get("file") else checkpoint.latest(run_dir)
    return {
        "checkpoint": str(ckpt.relative_to(run_dir)) if ckpt.is_relative_to(run_dir) else str(ckpt),
        "checkpoint_step": run.step,
        "checkpoint_sha256": loaded.get("sha256") or checkpoint.sha256(ckpt),
        "config_sha256": run_config.sha256(run_dir),
    }


def _warm_up(run: LoadedRun, splits: list[str]) -> None:
    """Renders one frame untimed, so kernel compilation and caches stay out of the FPS."""
    frames = next((run.frames(s) for s in splits if run.frames(s)), [])
    if frames:
        with torch.no_grad():
            params = to_device(body_args(run.body_params(frames[0].timestep), torch.float32), run.avatar.device)
            bg = torch.tensor(run.data.background, dtype=torch.float32, device=run.avatar.device)
            run.avatar.render(run.avatar.pose(params), frames[0], bg)


def _train_stats(run_dir: Path) -> dict[str, float | None]:
    """Training time (and peak memory, where the trainer logged it) from ``metrics.jsonl``.

    The last line that parses counts: a training killed while it wrote a line leaves a torn
    one (which runs resumed before ``_open_log`` ended it went on writing after).
    """
    log = run_dir / "metrics.jsonl"
    last: dict[str, Any] = {}
    lines = log.read_text(errors="replace").splitlines() if log.is_file() else []
    for line in reversed(lines):
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(entry, dict):
            last = entry
            break
    return {"train_time_s": last.get("elapsed_s"), "train_peak_memory_mb": last.get("peak_memory_mb"),
            "train_peak_device_memory_mb": last.get("peak_device_memory_mb")}  # fmt: skip


class _MemoryPeak:
    """Peak memory of one evaluation: CUDA's allocator peak where CUDA ran, else the largest
    resident set sampled after each frame (the process-wide maximum would carry over from
    earlier runs evaluated by the same command)."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        self.rss = self.sample()

    @staticmethod
    def current_rss_mb() -> float:
        try:
            pages = int(Path("/proc/self/statm").read_text().split()[1])
            return pages * resource.getpagesize() / 2**20
        except (OSError, ValueError, IndexError):  # not Linux: the process-wide peak
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def sample(self) -> float:
        self.rss = max(getattr(self, "rss", 0.0), self.current_rss_mb())
        return self.rss

    def peak_mb(self) -> float:
        return peak_memory_mb(self.device) or self.sample()


def _versions() -> dict[str, str]:
    import skimage

    from avatarkit import __version__

    return {"avatarkit": __version__, "torch": torch.__version__, "scikit-image": skimage.__version__}
