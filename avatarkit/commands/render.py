"""``avatarkit render run=DIR|FILE``: videos, PNG frames and EXR depth/alpha passes of an avatar."""

from __future__ import annotations

from pathlib import Path

import cv2
import hydra
import numpy as np
from omegaconf import DictConfig
from tqdm import tqdm

from avatarkit import memory, outputs
from avatarkit.cli import check_settings, refuse_added_keys, reports_errors
from avatarkit.data.base import Frame
from avatarkit.data.images import MAX_SIDE, write_rgba
from avatarkit.avatar.avatar import scaled_camera
from avatarkit.errors import AvatarkitError
from avatarkit.export.exr import write_depth_exr
from avatarkit.export.render import VideoWriter, render_view, straight_rgba, turntable, world_up
from avatarkit.avatar.poses import dataset_pose, select_pose, sequence
from avatarkit.avatar.source import AvatarSource, Pose, open_source
from avatarkit.devices import resolve_device

MODES = ("motion", "turntable", "compare")


def camera_frame(source: AvatarSource, split: str, camera: int | None) -> Frame:
    """A camera of ``split`` (its first, or the one with index ``camera``, from any split)."""
    frames = source.frames(split)
    if camera is None:
        if not frames:
            raise AvatarkitError(f"split '{split}' has no cameras")
        return frames[0]
    for f in frames + source.frames("all"):
        if f.camera == int(camera):
            return f
    cameras = sorted({f.camera for f in source.frames("all")})
    raise AvatarkitError(f"camera {camera} is not a camera of this avatar's dataset (has {cameras})")


def shots(source: AvatarSource, cfg: DictConfig) -> tuple[str, list[tuple[Pose | None, Frame]], list[str]]:
    """What to render: a name and (pose, camera) pairs; pose None means the frame's own timestep."""
    if cfg.mode == "motion":
        poses, notes = sequence(source, cfg.split, cfg.pose_file)
        frame = camera_frame(source, cfg.split, cfg.camera)
        name = Path(cfg.pose_file).stem if cfg.pose_file else cfg.split
        return f"motion_{name}_cam{frame.camera:02d}", [(p, frame) for p in poses], notes
    if cfg.mode == "turntable":
        pose, notes = select_pose(source, cfg.split, cfg.timestep, cfg.pose_file, int(cfg.pose_index), cfg.canonical)
        frame = camera_frame(source, cfg.split if cfg.split != "all" else "train", cfg.camera)
        _, gs = source.posed(pose)
        weights = gs.opacities.detach().double().cpu().numpy()
        centre = (gs.means.detach().double().cpu().numpy() * weights[:, None]).sum(0) / max(weights.sum(), 1e-12)
        if int(cfg.frames) < 1:
            raise AvatarkitError(f"frames must be ≥ 1, got {cfg.frames}")
        cams = turntable(frame, centre, world_up(source.frames("all")), int(cfg.frames))
        return f"turntable_{pose.label}", [(pose, c) for c in cams], notes
    frames = source.frames(cfg.split)
    if not frames:
        raise AvatarkitError(f"split '{cfg.split}' has no frames")
    return f"compare_{cfg.split}", [(None, f) for f in frames], []


def check_size(todo: list[tuple[Pose | None, Frame]], n: int, scale: float, compare: bool) -> None:
    """Refuses, naming ``scale``, a render larger than an image may be or than memory holds."""
    if not todo:
        return
    W, H = max((scaled_camera(f, scale)[2:] for _, f in todo), key=lambda wh: wh[0] * wh[1])
    if W > MAX_SIDE or H > MAX_SIDE:
        raise AvatarkitError(f"scale={scale:g} renders {W}x{H} images, more than {MAX_SIDE} a side; lower scale")
    image = W * H * 4 * 4 * (3 if compare else 2)  # colour+depth, its copies, the ground truth beside it
    memory.require(memory.rasterizer_bytes(n, W, H) + image, f"rendering {n} Gaussians at {W}×{H}", "scale")


def render_frames(source: AvatarSource, todo: list[tuple[Pose | None, Frame]], cfg: DictConfig, out: Path,
                  video: VideoWriter | None) -> list[float]:  # fmt: skip
    """Renders every shot into the video and the PNG/EXR files; returns PSNRs against ground truth (compare)."""
    posed: dict[int, object] = {}
    psnrs = []
    for i, (pose, frame) in enumerate(tqdm(todo, desc="render", dynamic_ncols=True, leave=False)):
        if pose is None:  # compare: the frame's own timestep, posed once per timestep
            if frame.timestep not in posed:
                posed[frame.timestep] = source.posed(dataset_pose(source, frame.split, frame.timestep))[1]
            gs = posed[frame.timestep]
        else:
            key = id(pose)
            if key not in posed:
                posed[key] = source.posed(pose)[1]
            gs = posed[key]
        view = render_view(source, gs, frame, float(cfg.scale))
        image = view.rgb
        if cfg.mode == "compare":
            gt = _ground_truth(source, frame, view.rgb.shape[:2])
            psnrs.append(-10 * np.log10(max(float(((np.clip(view.rgb, 0, 1) - gt) ** 2).mean()), 1e-12)))
            image = np.concatenate([gt, view.rgb], 1)  # [H, 2W, 3]: ground truth | render
        if video is not None:
            video.write(image)
        if cfg.png:
            opaque = np.concatenate([np.clip(image, 0, 1), np.ones_like(image[..., :1])], -1)
            rgba = opaque if cfg.mode == "compare" else straight_rgba(view, source.background)
            write_rgba(out / "png" / f"{i:05d}.png", rgba)
        if cfg.exr:
            write_depth_exr(out / "exr" / f"{i:05d}.exr", view.depth, view.alpha, view.K, view.w2c)
    return psnrs


@hydra.main(version_base="1.3", config_path="pkg://avatarkit.conf", config_name="render")
@reports_errors
def main(cfg: DictConfig) -> None:
    refuse_added_keys(cfg, "render")
    check_settings(cfg, integers=("pose_index", "frames", "max_frames", "camera", "timestep"), numbers=("scale", "fps"),
                   optional=("camera", "timestep"))  # fmt: skip
    if cfg.mode not in MODES:
        raise AvatarkitError(f"mode must be one of {list(MODES)}, got {cfg.mode!r}")
    if not (cfg.video or cfg.png or cfg.exr):
        raise AvatarkitError("nothing to write: set at least one of video, png, exr to true")
    if not float(cfg.scale) > 0 or not float(cfg.fps) > 0:
        raise AvatarkitError(f"scale and fps must be > 0, got scale={cfg.scale} fps={cfg.fps}")
    source = open_source(str(cfg.run), cfg.outputs, cfg.backend, cfg.body_model_path, resolve_device(cfg.device))
    name, todo, notes = shots(source, cfg)
    if cfg.mode == "compare":
        source.data()  # fail before rendering when the ground truth is not there
    for note in notes:
        print(f"note: {note}")
    if cfg.max_frames and int(cfg.max_frames) > 0:
        todo = todo[: int(cfg.max_frames)]
    check_size(todo, len(source.avatar.gaussians), float(cfg.scale), cfg.mode == "compare")
    out = Path(cfg.out) if cfg.out else source.out_dir("render") / name
    with outputs.owning(out, "render", "out", planned(out, name, len(todo), cfg)):  # refused before rendering
        video = VideoWriter(out / f"{name}.mp4", float(cfg.fps)) if cfg.video else None
        try:
            psnrs = render_frames(source, todo, cfg, out, video)
        except BaseException:
            if video is not None:
                video.discard()  # no half-written video
            raise
        if video is not None:
            video.close()
    if video is not None:
        print(f"wrote {video.frames} frames at {cfg.fps:g} fps to {video.path}")
    written = [kind for kind in ("png", "exr") if cfg[kind]]
    if written:
        print(f"wrote {len(todo)} frames as {' and '.join(written)} to {out}")
    if psnrs:
        print(f"PSNR against ground truth: {np.mean(psnrs):.2f} dB over {len(psnrs)} frames")


def planned(out: Path, name: str, n: int, cfg: DictConfig) -> list[Path]:
    """The files a render writes into ``out``: the video, and the PNG and EXR frames."""
    files = [out / f"{name}.mp4"] if cfg.video else []
    for kind in ("png", "exr"):
        if cfg[kind]:
            files += [out / kind / f"{i:05d}.{kind}" for i in range(n)]
    return files


def _ground_truth(source: AvatarSource, frame: Frame, size: tuple[int, int]) -> np.ndarray:
    """The frame's image on the avatar's background, resized to the render's size. [H, W, 3]"""
    rgb = np.asarray(source.data().load(_dataset_frame(source, frame))[0])
    if rgb.shape[:2] != size:
        rgb = cv2.resize(rgb, (size[1], size[0]), interpolation=cv2.INTER_AREA)
    return rgb


def _dataset_frame(source: AvatarSource, frame: Frame) -> Frame:
    """The dataset's own record of a frame (an avatar file's cameras carry no image paths)."""
    if frame.image_path.is_file():
        return frame
    for f in source.data().frames(frame.split):
        if f.camera == frame.camera and f.timestep == frame.timestep:
            return f
    raise AvatarkitError(f"the dataset has no image of {frame.split} camera {frame.camera} timestep {frame.timestep}")
