"""The JavaScript the glTF and web-player tests run, installed from npm into the user cache.

Pinned versions (the player's own from :data:`avatarkit.export.web.PACKAGES`) go into
``<cache>/npm/<hash of the versions>/node_modules`` once, through a temporary folder and a
rename, so concurrent sessions never see a half-installed tree. Tests skip, saying why,
only when npm (or node) is missing.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from avatarkit.export.web import PACKAGES
from avatarkit.paths import cache_dir

#: Every package the tests use, pinned: the Khronos validator, the player's, PlayCanvas.
PINNED = {"gltf-validator": "2.0.0-dev.3.10", **PACKAGES, "playcanvas": "2.24.3"}


def node_modules() -> Path:
    """The installed ``node_modules`` folder of :data:`PINNED` (installed on first use)."""
    npm, node = shutil.which("npm"), shutil.which("node")
    if npm is None or node is None:
        pytest.skip("npm and node are needed to install the pinned JavaScript packages (Debian: apt-get install npm)")
    key = hashlib.sha256(json.dumps(PINNED, sort_keys=True).encode()).hexdigest()[:16]
    root = cache_dir("npm") / key
    done = root / "node_modules"
    if all((done / name / "package.json").is_file() for name in PINNED):
        return done
    tmp = Path(tempfile.mkdtemp(dir=root.parent, prefix=f".{key}.", suffix=".tmp"))
    try:
        (tmp / "package.json").write_text(json.dumps({"private": True, "dependencies": PINNED}))
        subprocess.run([npm, "install", "--no-audit", "--no-fund", "--ignore-scripts", "--loglevel=error"],
                       cwd=tmp, check=True, timeout=600, capture_output=True)  # fmt: skip
        try:
            os.rename(tmp, root)  # a concurrent install that won keeps its tree
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return done


VALIDATE = """
import validator from 'gltf-validator';
import fs from 'fs';
const reports = [];
for (const path of process.argv.slice(2)) {
  const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(path)), {maxIssues: 0});
  reports.push({path, issues: report.issues});
}
console.log(JSON.stringify(reports));
"""


def validate(paths: list[Path]) -> list[dict]:
    """The Khronos glTF validator's report on each GLB: ``{"path", "issues": {numErrors, messages...}}``."""
    modules = node_modules()
    script = modules.parent / "validate.mjs"
    if not script.is_file() or script.read_text() != VALIDATE:
        tmp = script.with_name(f".validate.{os.getpid()}.mjs")
        tmp.write_text(VALIDATE)
        os.replace(tmp, script)
    out = subprocess.run(["node", str(script), *map(str, paths)], check=True, capture_output=True, text=True, timeout=300)
    return json.loads(out.stdout)
