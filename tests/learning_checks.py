"""What the learning tests measure besides PSNR: the densifier's counts, whether the
positions trained, and a render of the trained avatar with the blended LBS rotation taken out."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Iterator

import pytest
import torch
from scipy.spatial import cKDTree
from torch.nn import functional as F

from avatarkit.avatar.run import LoadedRun, load_run
from avatarkit.deformers.lbs import LBS
from avatarkit.eval.evaluate import evaluate
from avatarkit.rotations import quat_to_rotmat


def novel_view_psnr(run_dir: Path, run: LoadedRun | None = None) -> float:
    """The val split's PSNR of the run's newest checkpoint (``run``: it, already loaded)."""
    run = load_run(run_dir) if run is None else run
    return evaluate(run, run_dir, ["val"], 0, write_images=False)["splits"]["val"]["psnr"]


def logged_counts(run_dir: Path) -> list[int]:
    """The Gaussian count at every logged step of the run (``metrics.jsonl``)."""
    return [json.loads(line)["n"] for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]


def moved_fraction(before: torch.Tensor, after: torch.Tensor, tol: float = 1e-6) -> float:
    """The fraction of ``after``'s positions farther than ``tol`` from every one of ``before``.

    With the positions frozen, survivors and clones stay exactly where a Gaussian started, so
    only split children (drawn around their parent) count as moved. [N0, 3], [N, 3]
    """
    dist, _ = cKDTree(before.detach().cpu().double().numpy()).query(after.detach().cpu().double().numpy())
    return float((dist > tol).mean())


@contextlib.contextmanager
def without_blended_rotation() -> Iterator[None]:
    """``LBS.skin`` with the posed frames R·R(q) replaced by R(q): the Gaussians keep their
    canonical orientation (positions are still skinned). The control of the rotation check."""
    skin = LBS.skin

    def unrotated(self, gaussians, posed):
        means, _, scales, opacities = skin(self, gaussians, posed)
        return means, quat_to_rotmat(F.normalize(gaussians["quats"], dim=-1)), scales, opacities

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(LBS, "skin", unrotated)
        yield

