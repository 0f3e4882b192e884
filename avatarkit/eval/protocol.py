"""Evaluation protocols: how a paper turned a render and a ground truth into its numbers.

A :class:`Protocol` fixes everything that changes the numbers besides the model: the
background both images sit on, which pixels count (full image, mask-multiplied or the
mask's bounding box), whether both images are rounded to 8 bits first, the PSNR and SSIM
variants, the LPIPS trunk and input range, and the optional test-time pose refinement.
The presets in ``conf/protocol/`` mirror the papers; ``docs/evaluation.md`` cites the code
each one follows.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from avatarkit.errors import AvatarkitError
from avatarkit.eval.metrics import PSNR_VARIANTS, SSIM_VARIANTS

REGIONS = ("full", "mask", "bbox")
TTO_OPTIMIZERS = ("sgd", "adam")


@dataclass(frozen=True)
class TTOSettings:
    """Test-time pose refinement: per test image, body parameters fitted to the image.

    GART's PeopleSnapshot evaluation (``solver.py``: ``testtime_pose_optimization``, called
    from ``tg_fitting_eval``): SGD on the base pose, the rest pose and the translation, lr
    3e-3 each, 300 steps, the rate halved every 70 steps, the training reconstruction loss.
    The avatar itself stays fixed.
    """

    enabled: bool = False
    splits: tuple[str, ...] = ("test",)
    steps: int = 300
    lr: float = 3e-3
    decay_every: int = 70
    decay_factor: float = 0.5
    optimizer: str = "sgd"
    params: tuple[str, ...] = ("global_orient", "body_pose", "transl")

    def __post_init__(self) -> None:
        if self.optimizer not in TTO_OPTIMIZERS:
            raise AvatarkitError(f"protocol.tto.optimizer '{self.optimizer}': expected one of {list(TTO_OPTIMIZERS)}")
        for name in ("steps", "decay_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < (0 if name == "steps" else 1):
                raise AvatarkitError(f"protocol.tto.{name} must be an integer >= {0 if name == 'steps' else 1}, got {value!r}")
        for name in ("lr", "decay_factor"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
                raise AvatarkitError(f"protocol.tto.{name} must be a positive number, got {value!r}")
        if not self.params:
            raise AvatarkitError("protocol.tto.params must name at least one body parameter")


@dataclass(frozen=True)
class LpipsSettings:
    """Which LPIPS and how images enter it.

    ``rescale`` maps 0..1 images to [-1, 1] before the trunk, the LPIPS authors' convention
    (``normalize=True``; nerfbaselines does it). Most avatar papers pass 0..1 images as they
    are (lpips' and torchmetrics' default ``normalize=False``): ``rescale: false``.
    ``scale`` multiplies values in tables only (1000 for GauHuman's LPIPS*).
    """

    net: str | None = "alex"
    rescale: bool = True
    scale: float = 1.0

    def __post_init__(self) -> None:
        if self.net not in (None, "alex", "vgg"):
            raise AvatarkitError(f"protocol.lpips.net '{self.net}': expected alex, vgg or null")


@dataclass(frozen=True)
class Protocol:
    """One paper's way of measuring; the defaults are nerfbaselines' default protocol.

    Attributes:
        name: the preset's name, recorded in results.json and used to group tables.
        mirrors: the paper and code the preset follows.
        background: "dataset" (the subject's own) or an RGB triple in 0..1; the render uses
            it and the ground truth is recomposited onto it from its alpha or mask.
        quantize: round both images to 8 bits first, as metrics read from saved PNGs are.
        region: "full" image, "mask" (both images multiplied by the foreground mask) or
            "bbox" (both cropped to the mask's bounding box).
        extra_regions: further regions reported beside the main one (HUGS: bbox).
        bbox_inclusive: the crop keeps the last foreground row and column (HUGS's drops them).
        fill_outside_box: pixels of the render outside the projected, ``box_margin``-grown
            box of the posed body are set to the background (GauHuman).
        box_margin: metres.
        psnr: "image" or "channel_mean".
        ssim: "skimage", "3dgs" or "skimage_uniform".
        lpips: see :class:`LpipsSettings`.
        tto: see :class:`TTOSettings`.
    """

    name: str = "nerfbaselines"
    mirrors: str = "nerfbaselines default protocol (evaluation.py DefaultEvaluationProtocol, metrics.py)"
    background: str | tuple[float, float, float] = "dataset"
    quantize: bool = True
    region: str = "full"
    extra_regions: tuple[str, ...] = ()
    bbox_inclusive: bool = True
    fill_outside_box: bool = False
    box_margin: float = 0.05
    psnr: str = "image"
    ssim: str = "skimage"
    lpips: LpipsSettings = field(default_factory=LpipsSettings)
    tto: TTOSettings = field(default_factory=TTOSettings)

    def __post_init__(self) -> None:
        if self.background != "dataset":
            bg = self.background
            if isinstance(bg, str) or len(bg) != 3 or not all(isinstance(c, (int, float)) and 0 <= c <= 1 for c in bg):
                raise AvatarkitError(f"protocol.background must be 'dataset' or [r, g, b] in 0..1, got {bg!r}")
        for region in (self.region, *self.extra_regions):
            if region not in REGIONS:
                raise AvatarkitError(f"protocol region '{region}': expected one of {list(REGIONS)}")
        if self.psnr not in PSNR_VARIANTS:
            raise AvatarkitError(f"protocol.psnr '{self.psnr}': expected one of {list(PSNR_VARIANTS)}")
        if self.ssim not in SSIM_VARIANTS:
            raise AvatarkitError(f"protocol.ssim '{self.ssim}': expected one of {list(SSIM_VARIANTS)}")

    @property
    def regions(self) -> tuple[str, ...]:
        return (self.region, *[r for r in self.extra_regions if r != self.region])

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any]) -> "Protocol":
        """Builds a protocol from plain config values; unknown keys name the accepted ones."""
        cfg = dict(cfg)
        nested = {"lpips": LpipsSettings, "tto": TTOSettings}
        _check_keys("protocol", cfg, cls)
        for key, kind in nested.items():
            if key in cfg:
                if not isinstance(cfg[key], Mapping):
                    raise AvatarkitError(f"protocol.{key} must be a mapping, got {cfg[key]!r}")
                sub = dict(cfg[key])
                _check_keys(f"protocol.{key}", sub, kind)
                for k, v in sub.items():
                    if isinstance(v, list):
                        sub[k] = tuple(v)
                cfg[key] = kind(**sub)
        for key in ("background", "extra_regions"):
            if isinstance(cfg.get(key), list):
                cfg[key] = tuple(cfg[key])
        return cls(**cfg)

    def to_dict(self) -> dict[str, Any]:
        """Plain values for results.json (tuples as lists)."""
        def plain(v: Any) -> Any:
            if isinstance(v, dict):
                return {k: plain(x) for k, x in v.items()}
            return list(v) if isinstance(v, tuple) else v

        return plain(dataclasses.asdict(self))


def _check_keys(where: str, cfg: Mapping[str, Any], kind: type) -> None:
    known = {f.name for f in dataclasses.fields(kind)}
    unknown = sorted(set(cfg) - known)
    if unknown:
        raise AvatarkitError(f"{where}: unknown key(s) {unknown}; accepted: {sorted(known)}")
