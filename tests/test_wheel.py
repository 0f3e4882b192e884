"""The built wheel carries its configs: `avatarkit train` runs from a folder outside the repo."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

from builders import FAST

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_installs_and_trains_outside_the_repository(tmp_path):
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "-w", str(wheels), str(ROOT)], check=True, capture_output=True)  # fmt: skip
    wheel = next(wheels.glob("avatarkit-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert "avatarkit/conf/train.yaml" in names and "avatarkit/conf/method/gaussianavatars.yaml" in names
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True)  # fmt: skip
    work = tmp_path / "elsewhere"
    work.mkdir()
    # The wheel's copy comes first on the path, ahead of the editable checkout.
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"} | {"PYTHONPATH": str(site)}
    probe = subprocess.run([sys.executable, "-c", "import avatarkit; print(avatarkit.__file__)"], cwd=work, env=env,
                           capture_output=True, text=True, check=True)  # fmt: skip
    assert probe.stdout.strip().startswith(str(site))
    proc = subprocess.run([sys.executable, "-m", "avatarkit", "train", *FAST], cwd=work, env=env,
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert list((work / "outputs" / "gaussianavatars" / "synth_head").glob("*/checkpoints/*.pt"))
