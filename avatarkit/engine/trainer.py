"""The training loop shared by every method: sample a frame, pose, render, step, densify."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import resource
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch
import yaml
from tqdm import tqdm

from avatarkit import atomic, memory
from avatarkit.outputs import os_error_message
from avatarkit.devices import (deterministic_on_cpu, out_of_memory_names, peak_memory_mb, resolve_device, to_device,
                               to_host)
from avatarkit.checks import check_range
from avatarkit.body_models import named_body_config
from avatarkit.data.base import Frame
from avatarkit.data.images import write_rgba
from avatarkit.deformers import DEFORMERS
from avatarkit.densifiers import DENSIFIERS, StepContext
from avatarkit.avatar import checkpoint
from avatarkit.avatar.run_config import config_hash
from avatarkit.avatar.refinement import (CameraRefineSettings, CameraRefinement, PoseRefineSettings,
                                         PoseRefinement, refined_names, refinement_state, settings_of)
from avatarkit.avatar.body_box import box_mask
from avatarkit.avatar.avatar import (Avatar, body_args, build_components, camera_extent, raster_settings, scaled_camera,
                                     training_shape)
from avatarkit.engine.images import TrainingImages
from avatarkit.engine.losses import LossConfig, local_regularisers, mask_box, photometric, psnr, ssim
from avatarkit.engine.schedule import PaperSchedule
from avatarkit.gaussians import GaussianSet
from avatarkit.rasterizers import RASTERIZERS
from avatarkit.stage_timer import StageTimer
from avatarkit.errors import AvatarkitError


@dataclass(frozen=True)
class TrainSettings:
    iterations: int | None = None  # None: the paper's schedule length (schedule.paper_iterations)
    sh_degree: int = 3
    image_scale: float = 1.0  # resize images (and intrinsics) by this factor
    log_every: int = 50
    preview_every: int = 500  # 0: no preview images
    checkpoint_every: int = 1000
    on_nonfinite: str = "stop"  # NaN/Inf in loss, gradient or parameter: "stop" | "rollback"
    rollback_lr_factor: float = 0.5  # "rollback": learning rates are multiplied by this
    random_background: bool = False  # GART/HUGS: a random background colour every step (needs masks)
    # 3DGS-derived loops (GaussianAvatars, GauHuman, HUGS) densify between backward and the
    # optimiser step, so the rebuilt Gaussian tensors (no gradient yet) skip that step's update
    densify_before_step: bool = False
    frame_order: str = "uniform"  # uniform: one frame drawn with replacement per step (GART) | epochs: shuffled passes
    device_images_mb: float = 2048.0  # off the CPU: training images kept on the device up to this size
    # per-timestep body parameters and per-camera calibration learned with the avatar (avatar/refinement.py)
    refine_poses: dict[str, Any] = field(default_factory=lambda: dataclasses.asdict(PoseRefineSettings()))
    refine_cameras: dict[str, Any] = field(default_factory=lambda: dataclasses.asdict(CameraRefineSettings()))

    def __post_init__(self) -> None:
        """Refuses settings of the wrong type or range before any data or model is built."""
        check_range("train.iterations", self.iterations, 1, integer=True, optional=True)
        check_range("train.sh_degree", self.sh_degree, 0, 3, integer=True)
        check_range("train.image_scale", self.image_scale, 0, 16, open_low=True)
        check_range("train.log_every", self.log_every, 1, integer=True)
        check_range("train.preview_every", self.preview_every, 0, integer=True)
        # the loop saves when step % checkpoint_every == 0
        check_range("train.checkpoint_every", self.checkpoint_every, 1, integer=True)
        if self.frame_order not in ("uniform", "epochs"):
            raise AvatarkitError(f"train.frame_order must be 'uniform' or 'epochs', got {self.frame_order!r}")
        if self.on_nonfinite not in ("stop", "rollback"):
            raise AvatarkitError(f"train.on_nonfinite must be 'stop' or 'rollback', got {self.on_nonfinite!r}")
        check_range("train.rollback_lr_factor", self.rollback_lr_factor, 0, 1, open_low=True, open_high=True)
        check_range("train.device_images_mb", self.device_images_mb, 0)
        settings_of(PoseRefineSettings, "train.refine_poses", self.refine_poses)
        settings_of(CameraRefineSettings, "train.refine_cameras", self.refine_cameras)


class NonFiniteError(AvatarkitError):
    """A NaN or Inf appeared in the loss, a gradient or a parameter."""


@dataclass(frozen=True)
class LearningRates:
    means: float = 1.6e-4
    means_final: float = 1.6e-6
    means_scale_by_extent: bool = True  # 3DGS multiplies position lrs by the scene radius
    quats: float = 1e-3
    scales: float = 5e-3
    opacities: float = 0.05
    sh_dc: float = 2.5e-3
    sh_rest: float = 1.25e-4
    eps: float = 1e-15
    body: float = 1e-4  # trainable parts of the body model (the cage's offsets)
    extra: dict[str, float] = field(default_factory=dict)  # deformer networks, by parameter prefix
    extra_final: dict[str, float] = field(default_factory=dict)  # lr.extra groups that decay: their final rate


def _open_log(path: Path) -> TextIO:
    """The metrics log, for appending; a line torn by a killed run is ended first, so the
    resumed run's lines stay whole."""
    torn = False
    if path.is_file() and path.stat().st_size:
        with path.open("rb") as f:
            f.seek(-1, os.SEEK_END)
            torn = f.read(1) != b"\n"
    log = path.open("a")
    if torn:
        log.write("\n")
    return log


def append_line(log: TextIO, path: Path, line: str) -> None:
    """Appends one whole line to the open log at ``path`` and flushes it; a filesystem error
    (a full disk) becomes one line naming the file and the cause."""
    try:
        log.write(line + "\n")
        log.flush()
    except OSError as exc:
        raise AvatarkitError(os_error_message(exc, path)) from exc


class Trainer:
    """Trains one avatar from a resolved run config (plain dicts, as the CLI hands it over).

    Args:
        cfg: the run config: ``data``, ``body_model``, ``deformer``, ``densifier``,
            ``rasterizer``, ``train``, ``schedule``, ``lr``, ``loss``, ``render``, ``seed`` and
            ``device`` (``auto``, ``cpu``, ``cuda``, ``cuda:N``; see :mod:`avatarkit.devices`).
        run_dir: where checkpoints, the metrics log and previews go.
    """

    def __init__(self, cfg: dict[str, Any], run_dir: Path):
        self.cfg, self.run_dir = cfg, run_dir
        self.device = resolve_device(cfg.get("device", "auto"))
        if cfg["rasterizer"]["name"] == "gsplat" and self.device.type != "cuda":  # before any data is read
            raise AvatarkitError(f"rasterizer=gsplat renders CUDA tensors and this run is on device={self.device}; "
                                 "use device=cuda, or rasterizer=auto (the fastest for the device)")  # fmt: skip
        self.settings = TrainSettings(**cfg["train"])
        self.lrs = LearningRates(**cfg["lr"])
        self.loss_cfg = LossConfig(**cfg["loss"])
        paper_schedule = PaperSchedule(**cfg["schedule"])
        self.schedule = paper_schedule.scaled(self.settings.iterations)
        self.paper_iterations = paper_schedule.paper_iterations
        torch.manual_seed(cfg["seed"])
        # The frame sampler and the random backgrounds draw on the CPU on every device, so a
        # run samples the same frames wherever it trains, and its state is device-free.
        self.rng = torch.Generator().manual_seed(cfg["seed"])
        self.epoch: list[int] = []  # frame_order=epochs: the frames left in this pass, drawn from the end

        self.data, body, deformer = build_components(cfg)
        # config.yaml, checkpoints and avatar files name the body model that ran, not 'auto'
        self.cfg = cfg = {**cfg, "body_model": named_body_config(cfg["body_model"], self.data.body_kind)}
        self.frames = self.data.frames("train")
        if not self.frames:
            raise AvatarkitError("the dataset's train split is empty")
        self.extent = camera_extent(self.frames)
        W = max(round(f.width * self.settings.image_scale) for f in self.frames)
        H = max(round(f.height * self.settings.image_scale) for f in self.frames)
        memory.require(4 * 4 * W * H * 3, f"a {W}×{H} training image", "train.image_scale")
        cache_mb = float(cfg["data"].get("cache_mb", 0))
        memory.require(cache_mb * 2**20, f"an image cache of {cache_mb:g} MB", "data.cache_mb")
        self.densifier = DENSIFIERS.build(cfg["densifier"])
        rasterizer, raster = RASTERIZERS.build(cfg["rasterizer"]), raster_settings(cfg["render"])
        self.background = torch.tensor(self.data.background, dtype=torch.float32, device=self.device)

        shape = training_shape(self.data, body)
        deformer.prepare(shape)
        rest = body(**shape)  # the subject's shape at rest
        params, attrs = deformer.initial(rest, self.settings.sh_degree)
        n = next(iter(params.values())).shape[0]
        memory.require(memory.rasterizer_bytes(n, W, H), f"rendering {n} Gaussians at {W}×{H}", "train.image_scale")
        # Built on the CPU (the same start on every device), then moved with everything it holds.
        self.avatar = Avatar(body, deformer, GaussianSet(params, attrs), self.settings.sh_degree, rasterizer,
                             raster).to(self.device)  # fmt: skip
        self.images = TrainingImages(self.data, self.frames, self.settings.image_scale, self.device,
                                     self.settings.device_images_mb)  # fmt: skip
        self.densifier.check(self.avatar.gaussians)
        if self.loss_cfg.scale_local and "scales" not in self.avatar.gaussians.params:
            raise AvatarkitError("loss.scale_local regularises stored log-scales; the deformer decodes them (HUGS's "
                                 "triplane): set it to 0")  # fmt: skip
        self.lr_curves = self._lr_curves(paper_schedule.lr_groups())
        self.optimizer = self._make_optimizer()
        self.body_params = {t: to_device(body_args(self.data.body_params(t), torch.float32), self.device)
                            for t in self.data.timesteps("train")}  # fmt: skip
        self._make_refinement(paper_schedule.paper_iterations)
        # A body model without trainable parts (all but the cage) poses each timestep's mesh
        # once, unless its parameters are learned.
        self.body_out: dict[int, Any] = {}
        if self.poses is None and not any(p.requires_grad for p in body.parameters()):
            with torch.no_grad():
                self.body_out = {t: body(**p) for t, p in self.body_params.items()}
        self.step = 0
        self.fitted = False  # the deformer's fit before training (Deformer.fit), done at the first step
        self.elapsed = 0.0  # training seconds before this process, for resumed runs
        self.lr_scale = 1.0  # lowered by each rollback after a numerical fault
        self.stage_timer = StageTimer.from_env()  # off unless AVATARKIT_STAGE_TIMER=1
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic.write_text(run_dir / "config.yaml", yaml.safe_dump(cfg, sort_keys=False))

    def _make_refinement(self, paper_iterations: int) -> None:
        """The learned body parameters and camera corrections, and their own Adam.

        Their steps start at ``from_step``, scaled to the run's length like the schedule;
        one Adam apart from the avatar's, so no moments gather before the start (GART steps
        a pose optimiser of its own from its start step on)."""
        poses = settings_of(PoseRefineSettings, "train.refine_poses", self.settings.refine_poses)
        cameras = settings_of(CameraRefineSettings, "train.refine_cameras", self.settings.refine_cameras)
        scale = self.schedule.iterations / paper_iterations
        names = refined_names(poses.lr, list(self.body_params[min(self.body_params)])) if poses.enabled else []
        self.poses = PoseRefinement(self.body_params, names, poses.joint, poses.rotation).to(self.device) if names else None
        self.cameras = CameraRefinement([f.camera for f in self.frames]).to(self.device) if cameras.enabled else None
        groups = [*(self.poses.groups(poses.lr) if self.poses else []), *(self.cameras.groups(cameras.lr) if self.cameras else [])]
        for group in groups:
            group["from_step"] = round((poses if group["name"].startswith("poses.") else cameras).from_step * scale)
        self.capture_optimizer = torch.optim.Adam(groups, eps=poses.eps) if groups else None

    def _capture_step(self) -> None:
        """Updates the learned capture parameters whose start has come (this step counted)."""
        opt = self.capture_optimizer
        if opt is None:
            return
        for group in opt.param_groups:
            if self.step + 1 <= group["from_step"]:
                for p in group["params"]:
                    p.grad = None  # not started: Adam skips it and gathers no moments
        opt.step()
        opt.zero_grad(set_to_none=True)

    def _posed(self, timestep: int):
        """The body model's output and the world-space Gaussians of a training timestep."""
        body_out = self.body_out.get(timestep)
        if body_out is None:
            params = self.body_params[timestep]
            body_out = self.avatar.body(**(self.poses.params(timestep, params) if self.poses else params))
        return body_out, self.avatar.deform(body_out)

    def _render(self, gs, frame: Frame, background: torch.Tensor, sh_degree: int | None = None):
        """Renders a training frame, through its camera's learned correction where there is one."""
        if self.cameras is not None:
            gs = self.cameras.correct(gs, frame)
        return self.avatar.render(gs, frame, background, self.settings.image_scale, sh_degree)

    def _check_finite(self, what: str, tensors: dict[str, torch.Tensor | None]) -> None:
        """Raises :class:`NonFiniteError` naming the step, the group and the count of bad values."""
        present = [t.detach() for t in tensors.values() if t is not None]
        # A sum is finite only if every value is (NaN and ±Inf propagate): one reduction per
        # tensor and one host sync per call; the exact check below runs only when a sum is not
        # finite, i.e. on a fault or on an overflowing sum of finite values.
        if not present or bool(torch.isfinite(torch.stack([t.sum() for t in present])).all()):
            return
        for name, t in tensors.items():
            if t is not None and not bool(torch.isfinite(t).all()):
                bad = int((~torch.isfinite(t.detach())).sum())
                raise NonFiniteError(f"step {self.step + 1}: {what} '{name}' has {bad} non-finite value(s)")

    def _rollback(self, fault: NonFiniteError) -> None:
        """Returns to the newest checkpoint with lower learning rates (``on_nonfinite=rollback``)."""
        ckpts = sorted((self.run_dir / "checkpoints").glob("step-*.pt"))
        if not ckpts:
            raise NonFiniteError(f"{fault}; no checkpoint to roll back to yet") from fault
        self.load_state(checkpoint.load(ckpts[-1]))
        for group in self._groups():  # the faulty step's gradients (learned poses, networks) go with it
            for p in group["params"]:
                p.grad = None
        self.lr_scale *= self.settings.rollback_lr_factor
        for group in self._groups():
            group["lr"] *= self.settings.rollback_lr_factor
        tqdm.write(f"{fault}; rolled back to step {self.step}, learning rates × {self.lr_scale:g}", file=sys.stderr)

    def _lr_curves(self, scheduled: set[str]) -> dict[str, tuple[float, float]]:
        """(initial, final) rate of every group whose rate follows the schedule, by group name:
        ``means`` (always) and each ``lr.extra`` prefix that decays or starts late.

        A method's schedule may name groups of its own deformer's networks; with another
        deformer swapped in (``gart`` with ``deformer=triangle_binding``) those groups do not
        exist and their schedule has nothing to apply to. A name that no registered deformer
        has is a typo and refused."""
        lr = self.lrs
        scale = self.extent if lr.means_scale_by_extent else 1.0
        extra = {**self.avatar.deformer.learning_rates, **lr.extra}
        known = {"means", *extra, *(k for name in DEFORMERS.names() for k in DEFORMERS.get(name).learning_rates)}
        for what, names in (("lr.extra_final", set(lr.extra_final)), ("schedule", scheduled)):
            unknown = sorted(names - known)
            if unknown:
                raise AvatarkitError(f"{what} names learning-rate group(s) {unknown}; groups: {sorted(known)}")
        curves = {"means": (lr.means * scale, lr.means_final * scale)}
        for key in (scheduled | set(lr.extra_final)) & set(extra):
            curves[key] = (extra[key], lr.extra_final.get(key, extra[key]))
        return curves

    def _make_optimizer(self) -> torch.optim.Adam:
        lr = self.lrs
        rates = {"means": self.lr_curves["means"][0], "quats": lr.quats, "scales": lr.scales,
                 "opacities": lr.opacities, "sh_dc": lr.sh_dc, "sh_rest": lr.sh_rest}  # fmt: skip
        opt = self.avatar.gaussians.make_optimizer(rates, eps=lr.eps)
        # The deformer's own networks, and through it the body model's trainable parts (cage offsets).
        extra = {**self.avatar.deformer.learning_rates, **lr.extra}  # the config's override the part's defaults
        for name, p in self.avatar.deformer.named_parameters():
            prefix = next((k for k in sorted(extra, key=len, reverse=True) if name.startswith(k)), None)
            if prefix is None and not name.startswith("body."):
                raise AvatarkitError(f"no learning rate for deformer parameter '{name}' (set lr.extra.<prefix>)")
            rate = extra[prefix] if prefix is not None else lr.body
            group = {"params": [p], "lr": rate, "name": f"deformer.{name}"}
            if prefix in self.lr_curves:
                group["lr_group"] = prefix  # its rate follows the schedule (_update_lr)
            opt.add_param_group(group)
        return opt

    def _update_lr(self) -> None:
        """Sets this step's rate of every scheduled group (position, late-starting or decaying networks)."""
        def rate(key: str) -> float:
            return self.schedule.lr(key, self.step, *self.lr_curves[key]) * self.lr_scale

        self.avatar.gaussians.set_lr("means", rate("means"))
        for group in self.optimizer.param_groups:
            if "lr_group" in group:
                group["lr"] = rate(group["lr_group"])

    def train_step(self) -> dict[str, float]:
        """One optimisation step; with the stage timer on, its stats add ``stage_ms/<stage>``."""
        self._fit_deformer()
        with self.stage_timer.step(), deterministic_on_cpu(self.device):
            stats = self._step()
        return stats | self.stage_timer.stats()

    def _fit_deformer(self, stop: Sequence[int] = ()) -> None:
        """The deformer's fit before training (:meth:`Deformer.fit`), once per run: at the first
        step or save, not in ``__init__``, so that a resumed run or one started from an avatar
        file, which load a fitted state, skip it. A stop request (``stop`` not empty) ends it
        early and leaves the run unfitted."""
        if not self.fitted:
            with deterministic_on_cpu(self.device):
                scale = self.schedule.iterations / self.paper_iterations
                self.fitted = self.avatar.deformer.fit(self.avatar.gaussians, scale, lambda: bool(stop))

    def _step(self) -> dict[str, float]:
        timer = self.stage_timer
        index = self._next_frame()
        frame = self.frames[index]
        gt, fg = self.images.get(index)  # [H, W, 3], [H, W, 1] or None
        background = self.background
        if self.settings.random_background:
            if fg is None:
                raise AvatarkitError(f"{frame.image_path}: train.random_background needs a mask or an RGBA image")
            background = torch.rand(3, generator=self.rng).to(self.device)  # drawn on the CPU, as on every device
            gt = gt + (background - self.background) * (1 - fg)  # recomposite onto the new colour
        self._update_lr()
        sh_degree = self.schedule.sh_degree(self.step, self.settings.sh_degree)
        with timer.stage("pose"):
            body_out, gs = self._posed(frame.timestep)
        with timer.stage("raster_forward"):
            out = self._render(gs, frame, background, sh_degree)
        out.meta.means2d.retain_grad()
        with timer.stage("loss"):
            terms = self._image_terms(out.rgb, out.alpha, gt, fg, frame, body_out)
            g = self.avatar.gaussians
            visible = (out.meta.radii > 0).all(-1).any(0)  # [N]
            if self.loss_cfg.xyz_local or self.loss_cfg.scale_local:  # GaussianAvatars', on stored face-local values
                terms |= local_regularisers(self.loss_cfg, g["means"], g["scales"], visible)
            terms |= self.avatar.deformer.regularisers(g, body_out, visible)
            terms |= self.densifier.regularisers(g)
            loss = sum(terms.values())
        with timer.stage("backward"):
            loss.backward()
        with timer.stage("finite_checks"):
            self._check_finite("loss", {"total": loss.detach()})
            self._check_finite("gradient", {g["name"]: g["params"][0].grad for g in self._groups()})
        densify = lambda step: self.densifier.step_post_backward(  # noqa: E731
            StepContext(step=step, gaussians=g, means2d=out.meta.means2d, radii=out.meta.radii,
                        world_scales_of=gs.axis_scales,
                        width=out.rgb.shape[1], height=out.rgb.shape[0], extent=self.extent,
                        schedule=self.schedule.densify, deformer=self.avatar.deformer,
                        error=(out.rgb.detach() - gt).abs().mean(-1))  # fmt: skip
        )
        if self.settings.densify_before_step:
            with timer.stage("densifier"):
                densify(self.step + 1)  # the step being taken, counted
        with timer.stage("optimiser"):
            self.optimizer.step()
            self._capture_step()
        with timer.stage("finite_checks"):
            self._check_finite("parameter", {g["name"]: g["params"][0] for g in self._groups()})
        with timer.stage("optimiser"):
            self.optimizer.zero_grad(set_to_none=True)
        self.step += 1
        if not self.settings.densify_before_step:
            with timer.stage("densifier"):
                densify(self.step)
        with torch.no_grad():
            stats = {"loss": float(loss), "psnr": float(psnr(out.rgb.clamp(0, 1), gt)), "n": len(g)}
        stats |= {k: float(v.detach()) for k, v in terms.items()}
        return stats

    def _next_frame(self) -> int:
        """The index of the next training frame, drawn with the CPU generator."""
        if self.settings.frame_order == "uniform":
            return int(torch.randint(len(self.frames), (1,), generator=self.rng, device="cpu"))  # cpu: the sampler's generator
        if not self.epoch:  # a new pass in a new order (3DGS's viewpoint stack, a shuffled DataLoader)
            self.epoch = torch.randperm(len(self.frames), generator=self.rng, device="cpu").tolist()  # cpu: the sampler's generator
        return self.epoch.pop()

    def _groups(self) -> list[dict[str, Any]]:
        """Every parameter group: the avatar's and the learned capture's."""
        return [*self.optimizer.param_groups, *(self.capture_optimizer.param_groups if self.capture_optimizer else [])]

    def _image_terms(self, rgb: torch.Tensor, alpha: torch.Tensor, gt: torch.Tensor, fg: torch.Tensor | None,
                     frame: Frame | None, body_out=None) -> dict[str, torch.Tensor]:  # fmt: skip
        """The photometric and mask terms, on the mask's padded bounding box where the method
        crops (GART), or in the posed body's projected box (GauHuman). rgb, gt: [H, W, 3];
        alpha, fg: [H, W, 1]"""
        cfg = self.loss_cfg
        needs = [k for k, on in (("mask", cfg.mask), ("mask_normalised", cfg.mask_normalised),
                                 ("box_crop_pad", cfg.box_crop_pad > 0)) if on]  # fmt: skip
        if needs and fg is None:
            raise AvatarkitError(f"{frame.image_path}: loss.{needs[0]} needs a mask or an RGBA image")
        if cfg.body_box_margin > 0:
            return self._body_box_terms(rgb, alpha, gt, fg, frame, body_out)
        if cfg.box_crop_pad > 0:
            rows, cols = mask_box(fg[..., 0], cfg.box_crop_pad)
            rgb, alpha, gt, fg = rgb[rows, cols], alpha[rows, cols], gt[rows, cols], fg[rows, cols]
        terms = photometric(cfg, rgb, gt, fg)
        if cfg.mask:
            terms["mask"] = cfg.mask * (alpha - fg).pow(2).mean()
        return terms

    def _body_box_terms(self, rgb, alpha, gt, fg, frame: Frame, body_out) -> dict[str, torch.Tensor]:
        """GauHuman's (train.py): L1 and the mask L2 over the pixels inside the projected box of
        the posed body's vertices grown by ``loss.body_box_margin``, D-SSIM on that box's
        bounding rectangle (``cv2.boundingRect``)."""
        cfg = self.loss_cfg
        K, w2c, W, H = scaled_camera(frame, self.settings.image_scale)
        vertices = body_out.vertices[0].detach().double().cpu().numpy()  # the box is not differentiated
        box = torch.as_tensor(box_mask(vertices, K, w2c, W, H, cfg.body_box_margin), device=rgb.device)  # [H, W]
        if not bool(box.any()):
            raise AvatarkitError(f"{frame.image_path}: the posed body's box projects outside the image "
                                 "(loss.body_box_margin needs the body in view)")  # fmt: skip
        terms = {}
        if cfg.l1:
            terms["l1"] = cfg.l1 * (rgb[box] - gt[box]).abs().mean()
        if cfg.mask:
            terms["mask"] = cfg.mask * (alpha[box] - fg[box]).pow(2).mean()
        if cfg.ssim:
            rows, cols = torch.where(box.any(1))[0], torch.where(box.any(0))[0]
            crop = slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1)
            terms["ssim"] = cfg.ssim * (1 - ssim(rgb[crop], gt[crop]))
        return terms

    def fit(self) -> dict[str, float]:
        """Runs to the end of the schedule; returns the last logged stats (train PSNR, ...).

        SIGINT and SIGTERM (a cluster's pre-emption) end the current step, save a
        checkpoint and exit with 130 / 143; ``avatarkit train resume=<run>`` continues.
        """
        self.run_dir.mkdir(parents=True, exist_ok=True)
        log = _open_log(self.run_dir / "metrics.jsonl")
        total = self.schedule.iterations
        start = time.perf_counter() - self.elapsed
        last: dict[str, float] = {}
        window: list[dict[str, float]] = []
        with (out_of_memory_names("training", "densifier.max_gaussians, train.image_scale or train.device_images_mb"),
              _stop_requests() as stop, tqdm(total=total, initial=self.step, desc="train", dynamic_ncols=True) as bar):  # fmt: skip
            while self.step < total:
                self._fit_deformer(stop)
                if stop:
                    self.elapsed = time.perf_counter() - start
                    self.save(fit=False)
                    log.close()
                    where = f"at step {self.step}" if self.fitted else "during the deformer's fit (a resume fits it again)"
                    bar.write(f"stopped by signal {stop[0]} {where}; resume with: "
                              f"avatarkit train resume={self.run_dir}", file=sys.stderr)  # fmt: skip
                    raise SystemExit(128 + stop[0])
                try:
                    stats = self.train_step()
                except NonFiniteError as fault:
                    if self.settings.on_nonfinite != "rollback":
                        raise
                    self._rollback(fault)
                    bar.reset(total=total)
                    bar.update(self.step)
                    window.clear()
                    continue
                window.append(stats)
                bar.update(1)
                if self.step % self.settings.log_every == 0 or self.step == total:
                    last = {k: float(np.mean([w[k] for w in window])) for k in stats}
                    last |= {"step": self.step, "n": len(self.avatar.gaussians),
                             "elapsed_s": time.perf_counter() - start, "peak_memory_mb": _peak_rss_mb()}  # fmt: skip
                    device_peak = peak_memory_mb(self.device)
                    if device_peak is not None:
                        last["peak_device_memory_mb"] = device_peak
                    window.clear()
                    append_line(log, self.run_dir / "metrics.jsonl", json.dumps(last))
                    bar.set_postfix(loss=f"{last['loss']:.4f}", psnr=f"{last['psnr']:.2f}", n=len(self.avatar.gaussians))
                if self.settings.preview_every and self.step % self.settings.preview_every == 0:
                    self.preview()
                if self.step % self.settings.checkpoint_every == 0 or self.step == total:
                    self.elapsed = time.perf_counter() - start
                    self.save()
        log.close()
        return last

    def preview(self) -> Path:
        """Writes ground truth beside the render of a fixed train frame."""
        frame = self.frames[0]
        with torch.no_grad():
            _, gs = self._posed(frame.timestep)
            out = self._render(gs, frame, self.background)
        gt = self.images.get(0)[0]
        path = self.run_dir / "previews" / f"step-{self.step:07d}.png"
        side = torch.cat([gt, out.rgb.clamp(0, 1)], dim=1).cpu()  # [H, 2W, 3]
        write_rgba(path, torch.cat([side, torch.ones_like(side[..., :1])], -1).numpy())
        return path

    def state(self) -> dict[str, Any]:
        """Everything a resume needs, as CPU tensors: a checkpoint opens on any device."""
        rng = {"torch": torch.get_rng_state(), "sampler": self.rng.get_state(),
               "epoch": torch.tensor(self.epoch, dtype=torch.long, device="cpu")}  # cpu: checkpoint data  fmt: skip
        if self.device.type == "cuda":  # the device's own stream (densifiers draw there)
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        return to_host({
            "format": "avatarkit-checkpoint-1",
            "step": self.step,
            "config_hash": config_hash(self.cfg),
            "gaussians": {
                "params": {k: v.detach() for k, v in self.avatar.gaussians.params.items()},
                "attrs": self.avatar.gaussians.attrs,
            },
            "deformer": self.avatar.deformer.state_dict(),
            "fitted": self.fitted,
            "optimizer": self.optimizer.state_dict(),
            "densifier": self.densifier.state_dict(),
            "refinement": refinement_state(self.poses, self.cameras),
            "capture_optimizer": self.capture_optimizer.state_dict() if self.capture_optimizer else {},
            "rng": rng,
            "sh_degree": self.settings.sh_degree,
            "elapsed_s": self.elapsed,
            "lr_scale": self.lr_scale,
        })

    def load_state(self, state: dict[str, Any]) -> None:
        """Continues from a checkpoint of this run: the same steps follow as if uninterrupted
        (on another device than the one that wrote it, the same schedule with that device's rounding
        and random stream)."""
        if state.get("config_hash") != config_hash(self.cfg):
            raise AvatarkitError(f"{self.run_dir}: the checkpoint was written with another config; cannot resume")
        self.avatar.gaussians = GaussianSet(state["gaussians"]["params"], state["gaussians"]["attrs"]).to(self.device)
        self.avatar.deformer.load_state_dict(state["deformer"])
        self.fitted = state.get("fitted", True)  # False only where a stop request ended the fit (save)
        self.optimizer = self._make_optimizer()
        self.optimizer.load_state_dict(state["optimizer"])  # moves the moments to their parameters' device
        self.densifier.load_state_dict(to_device(state["densifier"], self.device))
        self._load_refinement(state)
        torch.set_rng_state(state["rng"]["torch"])
        self.rng.set_state(state["rng"]["sampler"])
        self.epoch = [int(i) for i in state["rng"].get("epoch", [])]
        if self.device.type == "cuda" and "cuda" in state["rng"]:
            torch.cuda.set_rng_state(state["rng"]["cuda"], self.device)
        self.step, self.elapsed, self.lr_scale = state["step"], state["elapsed_s"], state["lr_scale"]

    def _load_refinement(self, state: dict[str, Any]) -> None:
        """Restores the learned capture parameters and their Adam from a checkpoint."""
        saved = state.get("refinement", {})
        with torch.no_grad():
            if self.poses is not None:
                for key, value in self.poses.values.items():
                    value.copy_(saved["poses"]["stored"][key])
            if self.cameras is not None:
                for name, p in self.cameras.parts.items():
                    p.copy_(saved["cameras"][name])
        if self.capture_optimizer is not None:
            self.capture_optimizer.load_state_dict(state["capture_optimizer"])

    def start_from(self, gaussians: dict[str, dict[str, torch.Tensor]], deformer_state: dict[str, Any]) -> None:
        """Starts from another avatar's Gaussians and deformer state (``train init_from=FILE``).

        Args:
            gaussians: ``params`` and ``attrs`` of a :class:`GaussianSet`, by name.
            deformer_state: the deformer's ``state_dict``.
        """
        self.avatar.gaussians = GaussianSet(gaussians["params"], gaussians["attrs"]).to(self.device)
        self.densifier.check(self.avatar.gaussians)
        self.avatar.deformer.load_state_dict(deformer_state)
        self.fitted = True
        self.optimizer = self._make_optimizer()

    def save(self, fit: bool = True) -> Path:
        """Writes ``checkpoints/step-<step>.pt``. With ``fit`` the deformer is fitted first, so
        that a checkpoint holds the avatar as training starts from it, at step 0 too; a stop
        during the fit saves without (the checkpoint says ``fitted: False``)."""
        if fit:
            self._fit_deformer()
        path = self.run_dir / "checkpoints" / f"step-{self.step:07d}.pt"
        checkpoint.save(path, self.state())
        return path


@contextlib.contextmanager
def _stop_requests():
    """Collects SIGINT/SIGTERM into a list instead of dying mid-step (main thread only)."""
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return
    previous = {sig: signal.signal(sig, lambda signum, _frame: received.append(signum))
                for sig in (signal.SIGINT, signal.SIGTERM)}  # fmt: skip
    try:
        yield received
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _peak_rss_mb() -> float:
    """The process's peak resident memory so far (Linux reports kilobytes, macOS bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024

