"""``format=web`` in headless Chromium: the player (three.js + Spark's SplatSkinning) plays
the GLB's motion as avatarkit renders the same skin, and the PlayCanvas engine opens the
static GLB as it opens the same Gaussians' PLY.

Both pages load their JavaScript from the pinned npm packages installed in the user cache
(``npm_packages``); the tests skip, saying why, without npm, Chromium or Playwright.
"""

from __future__ import annotations

import functools
import http.server
import importlib.util
import json
import os
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch

from avatarkit.avatar.poses import sequence
from avatarkit.avatar.source import open_source
from avatarkit.export.gltf import avatar_glb
from avatarkit.export.ply import write_ply
from avatarkit.export.skin import skinned
from avatarkit.export.web import gltf_camera, player_settings, write_web
from npm_packages import node_modules
from tiny_avatars import psnr

sys.path.insert(0, str(Path(__file__).parents[1] / "viewer"))  # the viewer tests' Chromium driver
from browser import CHROMIUM, browser_page, screenshot  # noqa: E402

#: Rendered at twice the tiny subject's 64 px, so a pixel is not most of a limb.
SCALE = 2.0
#: The issue's bar for the player against avatarkit's render of the same skin.
PLAYER_PSNR = 35.0


@pytest.fixture(scope="module")
def modules():
    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"{CHROMIUM} not found: install Debian's 'chromium' package (tools/test.sh does so as root)")
    if importlib.util.find_spec("playwright") is None:
        pytest.skip("Python package 'playwright' not installed (pip install -e '.[dev]')")
    return node_modules()


class QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:  # no request lines in the test output
        pass


@contextmanager
def serving(folder: Path):
    """A static file server on 127.0.0.1 for ``folder``; yields its base URL."""
    handler = functools.partial(QuietHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


def canvas_image(page) -> np.ndarray:
    """The page's canvas as RGB in 0..1. [H, W, 3]"""
    return screenshot(page, page.locator("canvas").first.bounding_box()).astype(np.float64) / 255.0


#: The body methods, and the motion frames each is compared at (its first and last).
METHODS = ("gart", "hugs", "gauhuman")


def test_player_plays_the_motion_as_avatarkit_renders_the_skin(tiny_body, modules, tmp_path):
    scores = {}
    with browser_page(900, 700) as page:
        for method in METHODS:
            scores[method] = play_and_compare(page, open_source(str(tiny_body(method))), modules, tmp_path / method)
        # The controls: play advances the frame, the slider sets it (the last method's page).
        page.evaluate("async () => (await window.player).setFrame(0)")
        page.click("#play")
        page.wait_for_function("() => document.querySelector('#label').textContent !== '1 / 4'", timeout=20000)
        page.click("#play")
        page.evaluate("() => { const s = document.querySelector('#frame'); s.value = '2'; s.dispatchEvent(new Event('input')); }")
        assert page.evaluate("async () => (await window.player).frame") == 2
        assert page.locator("#label").inner_text() == "3 / 4"
    print("player vs avatarkit's skinned render, dB:", {m: [round(v, 2) for v in s] for m, s in scores.items()})
    assert min(min(s) for s in scores.values()) >= PLAYER_PSNR, scores


def play_and_compare(page, source, modules: Path, folder: Path) -> list[float]:
    """Exports ``source``'s player, plays its first and last frames in ``page`` through each
    frame's own camera, and returns the PSNRs against avatarkit's render of the same skin."""
    poses, _ = sequence(source, "all", None)
    glb = avatar_glb(source, poses, 25.0)
    frame = source.frames("test")[0]
    write_web(folder, glb.data, "avatar.glb", "player", player_settings(source, glb, frame, 25.0, SCALE), modules)
    assert (folder / "modules" / "@sparkjsdev/spark/dist/spark.module.js").is_file()  # the offline copy
    bg = torch.tensor(source.background, dtype=torch.float32)
    scores = []
    with serving(folder) as url:
        page.goto(url + "/index.html")
        assert page.evaluate("async () => (await window.player).frameCount") == len(poses) == 4
        assert page.locator("#error").inner_text() == ""
        for k in (0, len(poses) - 1):
            cam = next(f for f in source.frames("all") if f.timestep == poses[k].timestep)  # that frame's own camera
            c = gltf_camera(cam, glb.world, SCALE)
            page.evaluate("async ([k, K, w2c]) => { const p = await window.player; p.setCamera(K, w2c); "
                          "p.setFrame(k); await p.settle(); }", [k, c["K"], c["w2c"]])  # fmt: skip
            shot = canvas_image(page)
            with torch.no_grad():
                ref = source.avatar.render(skinned(glb.skin, glb.motion[k]), cam, bg, image_scale=SCALE).rgb.numpy()
            assert shot.shape == ref.shape
            scores.append(psnr(shot, ref))
    return scores


PLAYCANVAS_PAGE = """<!doctype html><html><body style="margin:0">
<script type="module">
import * as pc from "./node_modules/playcanvas/build/playcanvas.mjs";
const S = %(settings)s;
const canvas = document.createElement("canvas");
document.body.appendChild(canvas);
const app = new pc.Application(canvas, {graphicsDeviceOptions: {antialias: false, alpha: false, preserveDrawingBuffer: true}});
app.setCanvasFillMode(pc.FILLMODE_NONE);
app.setCanvasResolution(pc.RESOLUTION_FIXED, S.width, S.height);
app.start();
const camera = new pc.Entity();
camera.addComponent("camera", {clearColor: new pc.Color(...S.background), nearClip: 0.01, farClip: 100});
camera.camera.calculateProjection = (m) => m.set(S.projection);
const pose = new pc.Mat4().set(S.camToWorld);
camera.setPosition(pose.getTranslation());
camera.setEulerAngles(pose.getEulerAngles());
app.root.addChild(camera);
const load = (asset) => new Promise((resolve, reject) => { asset.ready(resolve); asset.on("error", reject); app.assets.add(asset); app.assets.load(asset); });
let shown = null;
window.show = async (kind) => {
  if (shown) shown.destroy();
  if (kind === "glb") {
    const asset = await load(new pc.Asset("glb", "container", {url: S.glb}));
    shown = asset.resource.instantiateRenderEntity();
  } else {
    const asset = await load(new pc.Asset("ply", "gsplat", {url: S.ply}));
    shown = new pc.Entity();
    shown.addComponent("gsplat", {asset});
  }
  app.root.addChild(shown);
  for (let i = 0; i < 40; i++) await new Promise((r) => requestAnimationFrame(r));
  return shown.findComponents("gsplat").length;
};
window.ready = true;
</script></body></html>"""


def test_playcanvas_opens_the_static_glb_as_the_ply(tiny_gart, modules, tmp_path):
    source = open_source(str(tiny_gart))
    glb = avatar_glb(source, [], 25.0)  # static: the canonical pose
    (tmp_path / "avatar.glb").write_bytes(glb.data)
    write_ply(tmp_path / "avatar.ply", glb.skin.gaussians, glb.skin.sh_degree)
    (tmp_path / "node_modules").symlink_to(modules)
    frame = source.frames("test")[0]
    c = gltf_camera(frame, np.eye(3), SCALE)  # a static reader shows the canonical splats untransformed
    (W, H), K = c["size"], np.asarray(c["K"])
    n, f = 0.01, 100.0
    P = np.array([[2 * K[0, 0] / W, 0, 1 - 2 * K[0, 2] / W, 0], [0, 2 * K[1, 1] / H, 2 * K[1, 2] / H - 1, 0],
                  [0, 0, -(f + n) / (f - n), -2 * f * n / (f - n)], [0, 0, -1, 0]])  # fmt: skip
    cam_to_world = np.linalg.inv(np.asarray(c["w2c"])) @ np.diag([1, -1, -1, 1])  # OpenCV → OpenGL axes
    settings = {"width": W, "height": H, "background": list(source.background), "glb": "avatar.glb", "ply": "avatar.ply",
                "projection": P.T.ravel().tolist(), "camToWorld": cam_to_world.T.ravel().tolist()}  # column-major
    (tmp_path / "playcanvas.html").write_text(PLAYCANVAS_PAGE % {"settings": json.dumps(settings)})
    with torch.no_grad():
        ref = source.avatar.render(glb.skin.gaussians, frame, torch.tensor(source.background), image_scale=SCALE).rgb.numpy()
    shots = {}
    with serving(tmp_path) as url, browser_page(900, 700) as page:
        page.goto(url + "/playcanvas.html")
        page.wait_for_function("() => window.ready === true")
        for kind in ("glb", "ply"):
            assert page.evaluate(f"async () => await window.show('{kind}')") == 1, kind
            shots[kind] = canvas_image(page)
    scores = {kind: psnr(shot, ref) for kind, shot in shots.items()}
    print("PlayCanvas against avatarkit's render, dB:", {k: round(v, 2) for k, v in scores.items()},
          "GLB vs PLY:", round(psnr(shots["glb"], shots["ply"]), 2))  # fmt: skip
    assert (shots["glb"].min(-1) < 0.8).mean() > 0.05  # the avatar is drawn
    assert abs(scores["glb"] - scores["ply"]) <= 0.5, scores
