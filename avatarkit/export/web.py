"""A folder that plays the avatar's motion in a browser: the .glb, a page and its player.

The page (``web/index.html``, ``web/player.js``) is three.js with Spark's ``SplatSkinning``;
it reads the GLB's skin and animation itself. Its JavaScript comes from the jsDelivr CDN
at the pinned versions of :data:`PACKAGES`, or, with ``modules=`` (a ``node_modules``
folder where those packages were installed with npm), from a copy of the few files it
imports placed beside the page, so the folder plays offline from any static file server.
"""

from __future__ import annotations

import json
import shutil
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from avatarkit.atomic import new_folder
from avatarkit.avatar.avatar import scaled_camera
from avatarkit.avatar.source import AvatarSource
from avatarkit.data.base import Frame
from avatarkit.errors import AvatarkitError
from avatarkit.export.gltf import AvatarGlb
from avatarkit.export.skin import skinned

#: The npm packages the page imports, pinned.
PACKAGES = {"three": "0.180.0", "@sparkjsdev/spark": "2.4.0"}
#: Where the page loads them from by default.
CDN = "https://cdn.jsdelivr.net/npm/"
#: Files of those packages the page and Spark import, under ``node_modules``.
MODULE_FILES = (
    "three/build/three.module.js",
    "three/build/three.core.js",
    "three/examples/jsm/controls/OrbitControls.js",
    "three/examples/jsm/postprocessing/Pass.js",
    "@sparkjsdev/spark/dist/spark.module.js",
)
#: The folder inside the export that holds the local copy.
LOCAL = "modules"


def import_map(local: bool) -> dict[str, Any]:
    """The page's import map: the CDN at the pinned versions, or the local copy."""
    def base(package: str) -> str:
        return f"./{LOCAL}/{package}/" if local else f"{CDN}{package}@{PACKAGES[package]}/"

    return {"imports": {
        "three": base("three") + "build/three.module.js",
        "three/addons/": base("three") + "examples/jsm/",
        "@sparkjsdev/spark": base("@sparkjsdev/spark") + "dist/spark.module.js",
    }}  # fmt: skip


def check_modules(modules: Path) -> None:
    """Refuses a ``node_modules`` folder without the pinned packages the page needs."""
    for package, version in PACKAGES.items():
        manifest = modules / package / "package.json"
        if not manifest.is_file():
            raise AvatarkitError(f"web_modules={modules}: no {package} there; install it with "
                                 f"'npm install {package}@{version}' (or leave web_modules unset for the CDN)")  # fmt: skip
        try:
            found = json.loads(manifest.read_text()).get("version")
        except (OSError, ValueError) as exc:
            raise AvatarkitError(f"{manifest}: not a readable package.json ({exc})") from exc
        if found != version:
            raise AvatarkitError(f"{manifest}: {package} {found}; the player is pinned to {version} "
                                 f"('npm install {package}@{version}')")  # fmt: skip
    missing = [f for f in MODULE_FILES if not (modules / f).is_file()]
    if missing:
        raise AvatarkitError(f"web_modules={modules}: missing {missing}")


def page(title: str, settings: dict[str, Any], local: bool) -> str:
    """The player's index.html with its import map and settings filled in."""
    template = resources.files("avatarkit.export").joinpath("web/index.html").read_text()
    escape = lambda text: text.replace("</", "<\\/")  # noqa: E731 - JSON inside a <script>
    return (template.replace("__TITLE__", title.replace("&", "&amp;").replace("<", "&lt;"))
            .replace("__IMPORTMAP__", escape(json.dumps(import_map(local), indent=2)))
            .replace("__SETTINGS__", escape(json.dumps(settings))))  # fmt: skip


def write_web(out: Path, glb: bytes, glb_name: str, title: str, settings: dict[str, Any],
              modules: Path | None = None) -> list[str]:  # fmt: skip
    """Writes the player folder ``out`` (new or empty) whole or not at all; returns its files.

    Args:
        out: the folder to create.
        glb: the avatar's GLB.
        glb_name: its file name in the folder.
        title: the page title.
        settings: the page's settings (image size, camera, background, fps, rasterizer settings).
        modules: a ``node_modules`` folder with :data:`PACKAGES` to copy, or None for the CDN.
    """
    if modules is not None:
        check_modules(Path(modules))
    files = [glb_name, "index.html", "player.js"]
    with new_folder(Path(out)) as tmp:
        (tmp / glb_name).write_bytes(glb)
        (tmp / "index.html").write_text(page(title, {**settings, "glb": f"./{glb_name}"}, modules is not None))
        (tmp / "player.js").write_text(resources.files("avatarkit.export").joinpath("web/player.js").read_text())
        for name in MODULE_FILES if modules is not None else ():
            target = tmp / LOCAL / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(Path(modules) / name, target)
            files.append(f"{LOCAL}/{name}")
    return files


def gltf_camera(frame: Frame, world: np.ndarray, scale: float = 1.0) -> dict[str, Any]:
    """A dataset camera in the GLB's world (rotated by ``world``): K and world→camera, OpenCV axes."""
    K, w2c, W, H = scaled_camera(frame, scale)
    world4 = np.eye(4)
    world4[:3, :3] = world
    return {"K": K.astype(float).tolist(), "w2c": (w2c.astype(np.float64) @ world4.T).tolist(), "size": [W, H]}


def player_settings(source: AvatarSource, avatar: AvatarGlb, frame: Frame, fps: float,
                    scale: float = 1.0) -> dict[str, Any]:  # fmt: skip
    """What the page needs besides the GLB: the first camera, image size, background, playback
    rate, the avatar's rasterizer settings and the orbit centre (the first frame's centroid)."""
    camera = gltf_camera(frame, avatar.world, scale)
    first = skinned(avatar.skin, avatar.motion[0]) if len(avatar.motion) else avatar.skin.gaussians
    centre = avatar.world @ first.means.double().mean(0).numpy()
    settings = source.avatar.settings
    return {"size": camera.pop("size"), "camera": camera, "background": [float(c) for c in source.background],
            "fps": float(fps), "target": centre.tolist(),
            "raster": {"eps2d": float(settings.eps2d), "antialiased": settings.rasterize_mode == "antialiased"}}  # fmt: skip
