"""HUGS's "trimlp" (``hugs_trimlp.py``): a Gaussian stores only its canonical position; its
offset, rotation, scale, opacity, colour and skinning weights are decoded from one learned
triplane by small heads, so neighbouring Gaussians share them smoothly. That smoothness is
what HUGS relies on in monocular captures.

Per Gaussian at canonical position x, with f(x) the triplane feature [3C] (three C-channel
planes, :class:`~avatarkit.deformers.skinning_weights.TriplaneWeights`):

    geometry:    h = GELU(L(GELU(L(f))))  (3C → 128 → 128)
                 offset = L(h) [3], rot6d = L(h) [6], scale = GELU(L(h)) [3] · multiplier
    appearance:  a = GELU(L(GELU(L(f))))  (3C → 64 → 64)
                 opacity = sigmoid(L(a)) [1], SH = L(a) [16·3]
    deformation: the weight source's decoder, softmax(logits / 0.1)

The Gaussian is skinned at x + offset with the weights read at x. Only x is a parameter of
the set; the multiplier is a per-Gaussian attribute that splits divide as they shrink a
stored scale (HUGS's ``scaling_multiplier / (0.8·N)``). Before training the heads are fitted
to the initial Gaussians (HUGS's ``optimize_init``): zero offsets, the normal frames, the
edge-pair scales, opacity 0.1, the initial colour and the body's weights.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import torch
from torch import Tensor, nn
from torch.nn import functional as F
from tqdm import tqdm

from avatarkit.body_models.base import BodyModelOutput
from avatarkit.deformers import skinning_weights as sw
from avatarkit.deformers.base import DEFORMERS
from avatarkit.deformers.last_result import LastResult
from avatarkit.deformers.lbs import LBS
from avatarkit.errors import AvatarkitError
from avatarkit.gaussians import Gaussians, GaussianSet, QuatScaleGaussians, inverse_sigmoid
from avatarkit.rotations import quat_to_rotmat, rot6d_to_rotmat, rotmat_to_6d, rotmat_to_quat

#: SH coefficients the appearance head decodes (degree 3), whatever degree is rendered.
SH_COEFFS = 16


class GeometryHead(nn.Module):
    """HUGS's ``GeometryDecoder``: one GELU trunk, linear heads for the offset, the 6-d
    rotation and the scale (GELU). PyTorch's default initialisation."""

    def __init__(self, in_dim: int, width: int = 128):
        super().__init__()
        self.trunk = sw.mlp([in_dim, width, width], nn.GELU)
        self.offset = nn.Linear(width, 3)
        self.rotation = nn.Linear(width, 6)
        self.scale = nn.Linear(width, 3)

    def forward(self, f: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """[N, in_dim] → offset [N, 3], rot6d [N, 6], scale [N, 3] (before the multiplier)"""
        h = F.gelu(self.trunk(f))
        return self.offset(h), self.rotation(h), F.gelu(self.scale(h))


class AppearanceHead(nn.Module):
    """HUGS's ``AppearanceDecoder``: a GELU trunk of width 64, a sigmoid opacity and 16×3 SH."""

    def __init__(self, in_dim: int, width: int = 64):
        super().__init__()
        self.trunk = sw.mlp([in_dim, width, width], nn.GELU)
        self.opacity = nn.Linear(width, 1)
        self.sh = nn.Linear(width, SH_COEFFS * 3)

    def forward(self, f: Tensor) -> tuple[Tensor, Tensor]:
        """[N, in_dim] → opacity [N] in (0, 1), SH [N, 16, 3]"""
        a = F.gelu(self.trunk(f))
        return torch.sigmoid(self.opacity(a))[:, 0], self.sh(a).view(-1, SH_COEFFS, 3)


class Decoded(NamedTuple):
    """A set's Gaussians as the heads decode them, in the canonical pose."""

    means: Tensor  # x + offset [N, 3]
    rotations: Tensor  # [N, 3, 3]
    scales: Tensor  # linear, possibly negative (GELU): only s² enters the covariance [N, 3]
    opacities: Tensor  # [N]
    sh: Tensor  # the rendered degree's coefficients [N, K, 3]


@DEFORMERS.register("trimlp")
class Trimlp(LBS):
    """LBS of Gaussians whose attributes are decoded from the skinning triplane (HUGS)."""

    learning_rates = {**LBS.learning_rates, "geometry": 1e-3, "appearance": 1e-3}  # cfg.human.lr geometry, appearance

    @dataclass(frozen=True)
    class Config(LBS.Config):
        #: The heads read the triplane source's planes; no other source has them.
        weights: str = field(default="triplane", metadata={"group": "weights"})
        shape_output: str = "quaternion"  # the decoded rotation and scale, as HUGS renders them
        prefit_steps: int = 7000  # gs_trainer.py: optimize_init(human_gs, num_steps=7000); paper steps, scaled

    #: Adam rates of the fit before training (init_opt.py: 1e-3, the deformation head 5e-4).
    prefit_rates = {"weight_source.planes": 1e-3, "geometry": 1e-3, "appearance": 1e-3, "weight_source.decoder": 5e-4}

    def __init__(self, cfg: Config, body):
        super().__init__(cfg, body)
        self._last_features: LastResult[Tensor] = LastResult()
        self._last_decoded: LastResult[Decoded] = LastResult()
        if self.source_cls is not sw.TriplaneWeights:
            raise AvatarkitError(f"deformer 'trimlp' decodes its Gaussians from the triplane weight source; "
                                 f"deformer.weights must be 'triplane', got '{self.source_cls.__name__}'")  # fmt: skip
        stored = [k for k in ("knn_std_q", "knn_std_s", "knn_std_o", "knn_std_color", "knn_std_sh", "small_scale")
                  if getattr(cfg, k)]  # fmt: skip
        if stored:
            raise AvatarkitError(f"deformer.{stored[0]} regularises stored attributes; deformer 'trimlp' decodes "
                                 "them from its triplane (set it to 0 or use deformer=hugs_per_gaussian)")  # fmt: skip
        if cfg.shape_output != "quaternion":
            raise AvatarkitError("deformer 'trimlp' renders decoded rotations and scales: deformer.shape_output "
                                 f"must be 'quaternion', got {cfg.shape_output!r}")  # fmt: skip
        if cfg.prefit_steps < 0:
            raise AvatarkitError(f"deformer.prefit_steps must be ≥ 0, got {cfg.prefit_steps}")

    def prepare(self, shape: dict[str, Tensor]) -> None:
        # The heads are fitted together in fit(); the source's own fit would be undone.
        self.source_cfg = replace(self.source_cfg, prefit_steps=0)
        super().prepare(shape)
        features = 3 * self.source_cfg.channels
        self.geometry = GeometryHead(features)
        self.appearance = AppearanceHead(features)
        # (d+1)² of the run's SH degree: set by initial(), kept in checkpoints and avatar files.
        self.register_buffer("sh_count", torch.tensor(SH_COEFFS, device="cpu"))

    # -- decoding --------------------------------------------------------------------------

    def features(self, x: Tensor) -> Tensor:
        """Triplane features at canonical points, reused for the same ``x`` and planes. [N, 3C]"""
        return self._last_features.get((x, self.weight_source.planes), lambda: self.weight_source.features(x))

    def _weights(self, x: Tensor) -> Tensor:
        return self.weight_source.from_features(self.features(x)).to(x.dtype)

    def decode(self, gaussians: GaussianSet) -> Decoded:
        """The heads at the set's positions (differentiable); the step's forward and its LBS
        term share one decode while nothing was updated in place."""
        x, multiplier = gaussians["means"], gaussians["scale_multiplier"]

        def heads() -> Decoded:
            f = self.features(x)
            offset, rot6d, scale = self.geometry(f)
            opacity, sh = self.appearance(f)
            return Decoded(x + offset, rot6d_to_rotmat(rot6d), scale * multiplier, opacity, sh[:, : int(self.sh_count)])

        return self._last_decoded.get((x, multiplier, *self.parameters()), heads)

    def forward(self, gaussians: GaussianSet, posed: BodyModelOutput) -> Gaussians:
        d = self.decode(gaussians)
        R, t = self.blend(gaussians["means"], posed)
        means = (R @ d.means[..., None])[..., 0] + t
        # |s| renders as s does (the covariance holds s²) and keeps the axis sizes positive.
        return self.output(means, R @ d.rotations, d.scales.abs(), d.opacities, d.sh)

    def canonical(self, gaussians: GaussianSet) -> QuatScaleGaussians:
        d = self.decode(gaussians)
        return QuatScaleGaussians(means=d.means, quats=rotmat_to_quat(d.rotations), scales=d.scales.abs(),
                                  opacities=d.opacities, sh=d.sh)  # fmt: skip

    def attributes(self, gaussians: GaussianSet) -> dict[str, Tensor]:
        """The stored position and multiplier, and the decoded rotation, log-scale, opacity logit
        and SH, as HUGS's densification reads them (its ``scales_tmp``, ``rotmat_tmp``, ...)."""
        with torch.no_grad():
            d = self.decode(gaussians)
        return {**gaussians.tensors(), "quats": rotmat_to_quat(d.rotations),
                "scales": d.scales.abs().clamp_min(1e-12).log(),
                "opacities": inverse_sigmoid(d.opacities.clamp(1e-7, 1 - 1e-7))[:, None],
                "sh_dc": d.sh[:, :1], "sh_rest": d.sh[:, 1:]}  # fmt: skip

    # -- initialisation --------------------------------------------------------------------

    def initial(self, rest: BodyModelOutput, sh_degree: int) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """The positions of :class:`LBS`'s initial Gaussians; the rest of them become the targets
        of the heads' fit (:meth:`fit`)."""
        start, _ = super().initial(rest, sh_degree)
        self.sh_count.fill_((sh_degree + 1) ** 2)
        x = start["means"]
        sh = torch.zeros(len(x), SH_COEFFS, 3, device=x.device)
        sh[:, :1] = start["sh_dc"]
        self._targets = {
            "offset": torch.zeros_like(x),
            "rot6d": rotmat_to_6d(quat_to_rotmat(start["quats"])),
            "scales": start["scales"].exp(),
            "opacity": torch.sigmoid(start["opacities"])[:, 0],
            "sh": sh,
            "weights": sw.topk_weights(self.tree, self.body.lbs_weights.float(), x, self.cfg.lbs_knn),
        }
        return {"means": x}, {"scale_multiplier": torch.ones(len(x), 1, device=x.device)}

    def fit(self, gaussians: GaussianSet, scale: float, stop: Callable[[], bool]) -> bool:
        """Fits the heads (and the positions) to :meth:`initial`'s targets, on their device, for
        ``prefit_steps`` × ``scale`` steps (at least one); stopped, puts the heads back."""
        targets = {k: v.to(gaussians["means"].device) for k, v in self._targets.items()}
        steps = max(1, round(self.cfg.prefit_steps * scale)) if self.cfg.prefit_steps else 0
        before = {k: v.detach().clone() for k, v in self.state_dict().items()}
        fitted = self.prefit(gaussians["means"].detach().clone(), targets, steps, stop)
        if fitted is None:
            self.load_state_dict(before)
            return False
        del self._targets
        with torch.no_grad():
            gaussians.params["means"].copy_(fitted)
        return True

    def prefit(self, x: Tensor, targets: dict[str, Tensor], steps: int, stop: Callable[[], bool]) -> Tensor | None:
        """HUGS's ``optimize_init``: Adam on the sum of the heads' MSEs to the initial values,
        the positions moving too (through the planes) at the training rate of ``means``, the
        rate halved after 1000 steps without improvement; every 1000th step is skipped, as
        HUGS's loop ``continue``s before its backward. Returns the fitted positions [N, 3], or
        None when ``stop()`` answered True before a step (the heads then partly trained)."""
        if steps <= 0:
            return x
        x = nn.Parameter(x)
        groups = [{"params": [x], "lr": 3.2e-4}]  # position_init 1.6e-4 × smpl_spatial 2
        for prefix, rate in self.prefit_rates.items():
            params = [p for name, p in self.named_parameters() if name.startswith(prefix)]
            groups.append({"params": params, "lr": rate})
        opt = torch.optim.Adam(groups, eps=1e-15)
        plateau = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, patience=1000, factor=0.5)
        for i in tqdm(range(steps), desc="fit the triplane heads", dynamic_ncols=True, mininterval=5.0):
            if stop():
                return None
            if i % 1000 == 0:
                continue
            f = self.weight_source.features(x)
            offset, rot6d, scale = self.geometry(f)
            opacity, sh = self.appearance(f)
            out = {"offset": offset, "rot6d": rot6d, "scales": scale, "opacity": opacity, "sh": sh,
                   "weights": self.weight_source.from_features(f)}  # fmt: skip
            loss = sum(F.mse_loss(out[k], v) for k, v in targets.items())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            plateau.step(loss.item())
        return x.detach()

    # -- losses ----------------------------------------------------------------------------

    def regularisers(self, gaussians: GaussianSet, posed: BodyModelOutput, visible: Tensor) -> dict[str, Tensor]:
        """HUGS's LBS term: the weights read at x against the top-k body weights at x + offset."""
        del posed, visible
        terms = self.weight_source.regularisers()
        if self.cfg.lbs_loss:
            x = gaussians["means"]
            at = self.decode(gaussians).means.detach()
            target = sw.topk_weights(self.tree, self.body.lbs_weights.float(), at, self.cfg.lbs_knn)
            terms["lbs"] = self.cfg.lbs_loss * F.mse_loss(self.weights(x)[:, : target.shape[1]], target)
        return terms
