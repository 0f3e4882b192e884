"""A web viewer (viser) that renders the avatar on the server with the project's rasterizer.

The browser sends its orbit camera; the server poses the avatar for the chosen frame and
sliders, renders it through that camera and sends the image back as the scene's
background. One render thread serves every client, re-rendering a client only when its
camera or the pose changed.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import viser
import viser.transforms as vtf

from avatarkit.data.base import Frame
from avatarkit.errors import AvatarkitError
from avatarkit.avatar.avatar import scaled_camera
from avatarkit.export.render import world_up
from avatarkit.avatar.source import AvatarSource, Pose
from avatarkit.gaussians import Gaussians
from avatarkit.rasterizers import RasterInputs, RasterSettings
from avatarkit.viewer.controls import apply_controls, expression_count, joint_controls


#: A static splat file has no run config: it renders with these.
STATIC_SETTINGS = RasterSettings(near_plane=0.01, far_plane=1e4)


@dataclass(frozen=True)
class ViewerSettings:
    host: str = "127.0.0.1"
    port: int = 8080
    fps: float = 10.0  # playback rate
    max_size: int = 512  # longest side of the rendered image, in pixels
    expressions: int = 10  # expression sliders (at most the body model's count)
    jpeg_quality: int = 90
    camera: int | None = None  # the dataset camera to start from (None: the first)


def viewer_camera(wxyz: np.ndarray, position: np.ndarray, fov: float, width: int, height: int, max_size: int) -> Frame:
    """A pinhole camera for viser's client camera (OpenCV axes, vertical field of view ``fov``)."""
    scale = min(1.0, max_size / max(width, height, 1))
    W, H = max(1, round(width * scale)), max(1, round(height * scale))
    f = 0.5 * H / np.tan(0.5 * fov)
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], np.float32)
    c2w = np.eye(4)
    c2w[:3, :3] = vtf.SO3(np.asarray(wxyz, np.float64)).as_matrix()
    c2w[:3, 3] = position
    return Frame(Path("<viewer>"), None, K, np.linalg.inv(c2w).astype(np.float32), W, H, 0, -1, "view")


class AvatarViewer:
    """Serves one avatar: orbit camera, frame slider, play/pause, pose and expression sliders.

    Args:
        source: the avatar, or None for a static splat file.
        poses: the sequence the frame slider walks through (empty for a static file).
        settings: host, port, playback and image size.
        static: world-space Gaussians and their SH degree of a static file.
        static_rasterizer: the backend that renders ``static``.
    """

    def __init__(self, source: AvatarSource | None, poses: list[Pose], settings: ViewerSettings,
                 static: tuple[Gaussians, int] | None = None, static_rasterizer=None):  # fmt: skip
        self.source, self.poses, self.settings = source, poses, settings
        self.static, self.static_rasterizer = static, static_rasterizer
        self._lock = threading.Lock()  # guards the posed Gaussians
        self._dirty: set[int] = set()
        self._clients: dict[int, viser.ClientHandle] = {}  # connected, by id (before viser lists them)
        self._wake = threading.Event()
        self._running = True
        self._gs: Gaussians | None = static[0] if static else None
        self.renders = 0
        self._frame_camera = self._initial_camera()  # checks settings.camera before serving anything
        self.server = viser.ViserServer(host=settings.host, port=settings.port, label="avatarkit", verbose=False)
        self.server.scene.world_axes.visible = False
        if source is not None:
            self.server.scene.set_up_direction(tuple(float(x) for x in world_up(source.frames("all"))))
        self._build_gui()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        if source is not None:
            self._repose()
        self._threads = [threading.Thread(target=self._render_loop, daemon=True, name="avatarkit-render"),
                         threading.Thread(target=self._play_loop, daemon=True, name="avatarkit-play")]  # fmt: skip
        for t in self._threads:
            t.start()

    @property
    def url(self) -> str:
        return f"http://{self.settings.host}:{self.server.get_port()}"

    # -- GUI -------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        n = len(self.poses)
        self.info = gui.add_markdown(self._info_text(0.0))
        shown = self.source is not None  # a static file has no sequence
        self.frame = gui.add_slider("frame", min=0, max=max(n - 1, 1), step=1, initial_value=0, disabled=n < 2,
                                    visible=shown)  # fmt: skip
        self.play = gui.add_checkbox("play", initial_value=False, disabled=n < 2, visible=shown)
        self.rate = gui.add_slider("fps", min=1.0, max=30.0, step=1.0, initial_value=float(self.settings.fps),
                                   visible=shown)  # fmt: skip
        self.frame.on_update(lambda _: self._repose())
        self.joints, self.expr = [], []
        self.rotations: dict[str, list] = {}
        if self.source is None:
            return
        body = self.source.avatar.body
        self.joints = joint_controls(body)
        if self.joints:
            with gui.add_folder("pose (°, axis-angle after the frame's)", expand_by_default=False):
                for c in self.joints:
                    self.rotations[c.label] = [
                        gui.add_slider(f"{c.label} {axis}", min=-90.0, max=90.0, step=1.0, initial_value=0.0)
                        for axis in "xyz"
                    ]
        self.n_expression = expression_count(body)
        count = min(self.settings.expressions, self.n_expression)
        if count:
            with gui.add_folder("expression (added to the frame's)", expand_by_default=False):
                self.expr = [gui.add_slider(f"expr {i}", min=-3.0, max=3.0, step=0.1, initial_value=0.0)
                             for i in range(count)]  # fmt: skip
        for handle in [*(h for hs in self.rotations.values() for h in hs), *self.expr]:
            handle.on_update(lambda _: self._repose())
        reset = gui.add_button("reset pose")
        reset.on_click(lambda _: self._reset())

    def _info_text(self, ms: float) -> str:
        n = len(self._gs.means) if self._gs is not None else 0
        label = self.poses[int(self.frame.value)].label if self.poses and hasattr(self, "frame") else "static"
        return f"**{label}** · {n} Gaussians · render {ms:.0f} ms"

    def _reset(self) -> None:
        for handle in [*(h for hs in self.rotations.values() for h in hs), *self.expr]:
            handle.value = 0.0

    # -- posing and cameras ----------------------------------------------------------------
    def _repose(self) -> None:
        """Poses the avatar for the frame slider and the pose/expression sliders."""
        if self.source is None or not self.poses:
            return
        pose = self.poses[min(int(self.frame.value), len(self.poses) - 1)]
        rotations = {label: tuple(float(h.value) for h in hs) for label, hs in self.rotations.items()}
        args = apply_controls(pose.args, self.joints, rotations, [float(h.value) for h in self.expr],
                              getattr(self, "n_expression", 0))  # fmt: skip
        _, gs = self.source.posed(Pose(pose.label, args, pose.timestep))
        with self._lock:
            self._gs = gs
        self._mark_all()

    def _initial_camera(self) -> Frame | None:
        """The first dataset camera; the viewer starts there, orbiting the avatar's centre."""
        if self.source is None:
            return None
        frames = self.source.frames("all")
        if self.settings.camera is None:
            return frames[0]
        chosen = [f for f in frames if f.camera == self.settings.camera]
        if not chosen:
            raise AvatarkitError(f"camera {self.settings.camera} is not a camera of this avatar's dataset "
                                 f"(has {sorted({f.camera for f in frames})})")  # fmt: skip
        return chosen[0]

    def _centre(self) -> np.ndarray:
        with self._lock:
            gs = self._gs
        if gs is None:
            return np.zeros(3)
        w = gs.opacities.detach().double().cpu().numpy()
        return (gs.means.detach().double().cpu().numpy() * w[:, None]).sum(0) / max(w.sum(), 1e-12)

    def _connect(self, client: viser.ClientHandle) -> None:
        centre = self._centre()
        frame = self._frame_camera
        if frame is not None:
            R, t = frame.w2c[:3, :3].astype(np.float64), frame.w2c[:3, 3].astype(np.float64)
            client.camera.up_direction = -R[1]  # OpenCV y points down
            client.camera.position = -R.T @ t
            client.camera.look_at = centre
            client.camera.fov = float(2 * np.arctan(0.5 * frame.height / frame.K[1, 1]))
        else:  # a static file: look at its centre from a few radii along +z, y up
            with self._lock:
                radius = float((self._gs.means - self._gs.means.mean(0)).norm(dim=-1).quantile(0.9))
            client.camera.up_direction = (0.0, 1.0, 0.0)
            client.camera.position = centre + np.array([0.0, 0.0, 3.0 * max(radius, 1e-3)])
            client.camera.look_at = centre
        self._clients[client.client_id] = client
        client.camera.on_update(lambda _: self._mark(client.client_id))
        self._mark(client.client_id)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        self._clients.pop(client.client_id, None)
        self._dirty.discard(client.client_id)

    def _mark(self, client_id: int) -> None:
        self._dirty.add(client_id)
        self._wake.set()

    def _mark_all(self) -> None:
        for client_id in list(self._clients):
            self._dirty.add(client_id)
        self._wake.set()

    # -- loops -------------------------------------------------------------------------------
    def _render_loop(self) -> None:
        while self._running:
            self._wake.wait(0.1)
            self._wake.clear()
            clients = dict(self._clients)
            for client_id in list(self._dirty):
                self._dirty.discard(client_id)
                client = clients.get(client_id)
                if client is None:
                    continue
                try:
                    self._render_client(client)
                except Exception as exc:  # a bad camera or a failed render must not end the loop
                    print(f"avatarkit view: render failed: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)

    def _render_client(self, client: viser.ClientHandle) -> None:
        cam = client.camera
        frame = viewer_camera(cam.wxyz, cam.position, cam.fov, cam.image_width, cam.image_height, self.settings.max_size)
        with self._lock:
            gs = self._gs
        if gs is None:
            return
        t0 = time.perf_counter()
        rgb = self.render(gs, frame)
        ms = 1000 * (time.perf_counter() - t0)
        client.scene.set_background_image(rgb, format="jpeg", jpeg_quality=self.settings.jpeg_quality)
        self.renders += 1
        self.info.content = self._info_text(ms)

    def render(self, gs: Gaussians, frame: Frame) -> np.ndarray:
        """The avatar (or the static file) through ``frame``'s camera, 8-bit RGB. [H, W, 3]"""
        with torch.no_grad():
            if self.source is not None:
                background = torch.tensor(self.source.background, dtype=torch.float32, device=gs.means.device)
                rgb = self.source.avatar.render(gs, frame, background).rgb
            else:  # a static file: world-space SH, on white
                assert self.static is not None and self.static_rasterizer is not None
                K, w2c, W, H = scaled_camera(frame, 1.0)
                inputs = RasterInputs(
                    means=gs.means, **gs.raster_shape(), opacities=gs.opacities, colors=gs.sh,
                    viewmats=torch.as_tensor(w2c, device=gs.means.device)[None], Ks=torch.as_tensor(K, device=gs.means.device)[None],
                    width=W, height=H,
                    sh_degree=self.static[1], backgrounds=torch.ones(1, 3, device=gs.means.device),
                )  # fmt: skip
                out = self.static_rasterizer(inputs, STATIC_SETTINGS)
                rgb = out.colors[0]
        return np.round(rgb.clamp(0, 1).cpu().numpy() * 255).astype(np.uint8)

    def _play_loop(self) -> None:
        while self._running:
            time.sleep(1.0 / max(float(self.rate.value), 1e-3))
            if self.play.value and len(self.poses) > 1:
                self.frame.value = (int(self.frame.value) + 1) % len(self.poses)

    def stop(self) -> None:
        self._running = False
        self._wake.set()
        self.server.stop()
