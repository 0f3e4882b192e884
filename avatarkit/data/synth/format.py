"""The ``synth`` dataset format: a synthetic subject made on first use, then cached."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from avatarkit import memory
from avatarkit.checks import check_range
from avatarkit.data.base import DATASETS, Frame
from avatarkit.data.nersemble import NersembleFormat
from avatarkit.data.synth.subject import GENERATOR_VERSION, KINDS, SUPERSAMPLE, make_subject
from avatarkit.digest import file_digest
from avatarkit.errors import AvatarkitError
from avatarkit.paths import cache_dir

# Written last into a finished subject; a folder without it is not used.
DONE_MARKER = "synth.json"


@dataclass
class SynthSpec:
    """What determines a synthetic subject's files (and so its cache key).

    Attributes:
        kind: "head" or "body".
        seed: makes shape, motion and appearance.
        resolution: image width and height.
        n_cameras: cameras in the ring (None: 10 for heads, 12 for bodies).
        n_frames: timesteps (None: 32); the last quarter is the test split.
        variant: "default" model file or the small "procedural" one.
    """

    kind: str = "head"
    seed: int = 0
    resolution: int = 128
    n_cameras: int | None = None
    n_frames: int | None = None
    variant: str = "default"

    def key(self) -> str:
        """``<kind>-<hash>`` of the spec, the generator version and the model file used."""
        data = {**asdict(self), "generator": GENERATOR_VERSION, "model": _model_fingerprint(self)}
        digest = hashlib.sha1(json.dumps(data, sort_keys=True).encode()).hexdigest()[:12]
        return f"{self.kind}-{digest}"


def _model_fingerprint(spec: SynthSpec) -> str:
    """Identifies the model file a "default" subject copies, so a new one regenerates it."""
    from avatarkit.body_models import files

    if spec.variant != "default":
        return f"{spec.variant}-{files.GENERATOR_VERSION}"
    return file_digest(Path(files.default_model_file(KINDS[spec.kind])), "sha1")


def cached_subject(spec: SynthSpec) -> Path:
    """The cached subject folder of ``spec``, generated first when missing.

    Generation writes into a temporary sibling folder that is renamed into place, so a
    crashed or concurrent run never leaves a half-written subject under the final name.
    """
    if spec.kind not in KINDS:
        raise AvatarkitError(f"data.kind '{spec.kind}': expected one of {sorted(KINDS)}")
    # The mesh rasterizer's supersampled buffers: depth, face id, barycentrics and RGBA per subpixel.
    subpixels = (spec.resolution * SUPERSAMPLE) ** 2
    memory.require(subpixels * 4 * 10, f"rendering a {spec.resolution}² synthetic subject", "data.resolution")
    root = cache_dir("subjects")
    final = root / spec.key()
    if (final / DONE_MARKER).is_file():
        return final
    tmp = root / f".tmp-{final.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        make_subject(tmp, spec.kind, spec.seed, spec.resolution, spec.n_cameras, spec.n_frames, spec.variant)
        (tmp / DONE_MARKER).write_text(json.dumps({**asdict(spec), "generator": GENERATOR_VERSION}, indent=1))
        if final.exists() and not (final / DONE_MARKER).is_file():
            shutil.rmtree(final)  # leftover of an older, interrupted layout
        try:
            os.rename(tmp, final)
        except OSError:
            if not (final / DONE_MARKER).is_file():  # not another run that finished first
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final


@DATASETS.register("synth")
class SynthFormat(NersembleFormat):
    """A synthetic head (FLAME) or body (SMPL), generated into the cache and read as nersemble."""

    @dataclass
    class Config(SynthSpec):
        """Settings of the ``synth`` format: the :class:`SynthSpec` of the subject, and

        Attributes:
            train_cameras: ring indices to train on (None: every camera the val split
                does not hold); ``[0, 3, 6, 9]`` of the 12-camera body ring is a
                sparse-view rig of four cameras 90 degrees apart.
            background: RGB in 0..1 behind the subject.
            cache_mb: bound of the decoded-image cache, in MiB.
        """

        train_cameras: list[int] | None = None
        background: tuple[float, float, float] = (1.0, 1.0, 1.0)
        cache_mb: float = 512.0

    def __init__(self, cfg: Config):
        _check_settings(cfg)
        spec = SynthSpec(**{f.name: getattr(cfg, f.name) for f in fields(SynthSpec)})
        root = cached_subject(spec)
        super().__init__(NersembleFormat.Config(root=str(root), background=cfg.background, cache_mb=cfg.cache_mb))
        self.cfg = cfg
        if cfg.train_cameras is not None:
            self._frames["train"] = _restrict_cameras(self._frames["train"], cfg.train_cameras)


def _restrict_cameras(frames: list[Frame], cameras: list[int]) -> list[Frame]:
    """The train frames of the listed cameras; a listed camera without train frames is refused."""
    if isinstance(cameras, (str, bytes)) or not all(isinstance(c, int) and not isinstance(c, bool) for c in cameras):
        raise AvatarkitError(f"data.train_cameras must be a list of camera indices, got {cameras!r}")
    available = sorted({f.camera for f in frames})
    missing = sorted(set(cameras) - set(available))
    if missing or not cameras:
        raise AvatarkitError(f"data.train_cameras: no training camera {missing or cameras!r}; "
                             f"the train split has cameras {available}")
    return [f for f in frames if f.camera in set(cameras)]


def _check_settings(cfg: SynthFormat.Config) -> None:
    """Refuses settings of the wrong type or range before anything is generated."""

    def integer(name: str, low: int, optional: bool = False) -> None:
        check_range(f"data.{name}", getattr(cfg, name), low, integer=True, optional=optional)

    if cfg.kind not in ("head", "body"):
        raise AvatarkitError(f"data.kind must be 'head' or 'body', got {cfg.kind!r}")
    integer("seed", 0)
    integer("resolution", 8)  # the upper bound is a memory estimate, made where the subject is generated
    integer("n_cameras", 1, optional=True)
    integer("n_frames", 1, optional=True)
