"""Drives ``avatarkit view`` from headless Chromium (Playwright): start, screenshot, move sliders."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]  # fmt: skip


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def running_viewer(args: list[str], cwd: Path, timeout: float = 120.0) -> Iterator[tuple[str, list[str]]]:
    """Starts ``avatarkit view ARGS`` and yields its URL (read from its output) and output lines."""
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    proc = subprocess.Popen([sys.executable, "-u", "-m", "avatarkit", "view", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    lines: list[str] = []
    try:
        deadline = time.monotonic() + timeout
        url = None
        while url is None:
            line = proc.stdout.readline()
            if not line:
                raise RuntimeError(f"avatarkit view exited ({proc.poll()}): {''.join(lines)}")
            lines.append(line)
            if "open http" in line:
                url = line.split("open ", 1)[1].split()[0]
            if time.monotonic() > deadline:
                raise RuntimeError(f"avatarkit view printed no URL in {timeout:.0f} s: {''.join(lines)}")
        yield url, lines
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@contextmanager
def browser_page(width: int = 900, height: int = 600) -> Iterator[object]:
    """A page in a fresh headless Chromium profile."""
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="avatarkit-chromium-")
    try:
        with sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, args=CHROMIUM_ARGS,
                                                       viewport={"width": width, "height": height})  # fmt: skip
            try:
                yield ctx.new_page()
            finally:
                ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


def screenshot(page, clip: dict | None = None) -> np.ndarray:
    """The page (or ``clip``) as RGB. [H, W, 3] uint8"""
    data = page.screenshot(clip=clip) if clip else page.screenshot()
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def wait_for(predicate, timeout: float = 60.0, every: float = 0.25) -> None:
    """Polls ``predicate()`` until it is true, or raises TimeoutError."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"condition not met in {timeout:.0f} s")
        time.sleep(every)


def wait_for_screenshot(page, clip: dict, condition, timeout: float = 60.0) -> np.ndarray:
    """Screenshots ``clip`` until ``condition(image)`` holds; returns that image."""
    shot: list[np.ndarray] = []

    def ok() -> bool:
        shot[:] = [screenshot(page, clip)]
        return bool(condition(shot[0]))

    wait_for(ok, timeout)
    return shot[0]


def docs_screenshot(args: list[str], out: Path, sliders: dict[str, float] | None = None,
                    size: tuple[int, int] = (1100, 700)) -> None:  # fmt: skip
    """Writes a screenshot of ``avatarkit view ARGS`` for the docs (``python tests/viewer/browser.py``).

    Args:
        args: the view command's overrides.
        out: the PNG to write.
        sliders: GUI sliders to set first, by label (their folders are opened).
        size: the browser window.
    """
    with running_viewer([f"port={free_port()}", *args], Path.cwd()) as (url, _), browser_page(*size) as page:
        page.goto(url)
        wait_for(lambda: float((screenshot(page).min(-1) < 200).mean()) > 0.04)
        notice = page.locator("button[class*=CloseButton]")  # the software-WebGL notice
        if notice.count():
            notice.first.click()
        for folder in ("pose", "expression") if sliders else ():
            page.get_by_text(folder, exact=False).first.click()
        for label, value in (sliders or {}).items():
            row = page.get_by_text(label, exact=True).first.locator("xpath=ancestor::div[.//input][1]")
            box = row.locator("input").last
            box.fill(f"{value:g}")
            box.press("Enter")
        time.sleep(3.0)  # the re-render after the last change
        out.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out), screenshot(page)[..., ::-1])


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="Screenshot avatarkit view for the docs.")
    parser.add_argument("out", type=Path)
    parser.add_argument("view_args", nargs="*", help="avatarkit view overrides, e.g. run=DIR")
    parser.add_argument("--slider", action="append", default=[], help="LABEL=VALUE, e.g. 'jaw x=25'")
    ns = parser.parse_args()
    docs_screenshot(ns.view_args, ns.out, {s.rsplit("=", 1)[0]: float(s.rsplit("=", 1)[1]) for s in ns.slider})
