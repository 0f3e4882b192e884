"""An outside package adds a component through the ``avatarkit.plugins`` entry-point group."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

from builders import FAST

PLUGIN = '''
from avatarkit.deformers import DEFORMERS
from avatarkit.deformers.triangle_binding import TriangleBinding

@DEFORMERS.register("shrunk_binding")
class ShrunkBinding(TriangleBinding):
    """Triangle binding whose Gaussians start at half the face scale."""

    def initial(self, rest, sh_degree):
        params, attrs = super().initial(rest, sh_degree)
        params["scales"] = params["scales"] - 0.6931
        return params, attrs
'''


def install_plugin(tmp: Path) -> Path:
    src = tmp / "src"
    (src / "avatarkit_shrunk").mkdir(parents=True)
    (src / "avatarkit_shrunk" / "__init__.py").write_text(PLUGIN)
    (src / "pyproject.toml").write_text(textwrap.dedent('''
        [build-system]
        requires = ["setuptools"]
        build-backend = "setuptools.build_meta"
        [project]
        name = "avatarkit-shrunk"
        version = "0.0.1"
        [project.entry-points."avatarkit.plugins"]
        shrunk = "avatarkit_shrunk"
        [tool.setuptools]
        packages = ["avatarkit_shrunk"]
    '''))
    site = tmp / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--target", str(site), str(src)], check=True, capture_output=True)  # fmt: skip
    return site


def run(args, cwd, site=None):
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    if site is not None:
        env["PYTHONPATH"] = str(site)
    return subprocess.run([sys.executable, "-m", "avatarkit", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)  # fmt: skip


def test_installed_plugin_registers_and_trains(tmp_path):
    site = install_plugin(tmp_path)
    listed = run(["list"], tmp_path, site)
    assert listed.returncode == 0 and "shrunk_binding" in listed.stdout, listed.stderr
    without = run(["train", "deformer.name=shrunk_binding", *FAST], tmp_path)
    assert without.returncode != 0 and "unknown deformer 'shrunk_binding'" in without.stderr
    trained = run(["train", "deformer.name=shrunk_binding", *FAST], tmp_path, site)
    assert trained.returncode == 0, trained.stderr
    config = next((tmp_path / "outputs").rglob("config.yaml")).read_text()
    assert "name: shrunk_binding" in config
