"""The face densifier of the seed essay: capacity goes where the per-region pixel error is,
with eyes and lips weighted to about ten times the cheek's density.

Between densifications every Gaussian accumulates the L1 error of the render at the pixel
under its 2D mean (``ctx.error`` sampled at ``ctx.means2d``, visible Gaussians only). At a
densification:

1. the budget is what 3DGS's gradient rule would densify (the number of Gaussians whose
   mean NDC gradient reaches ``grad_threshold``), so the pace stays ADC's;
2. each region r (``ctx.vertex_regions[ctx.anchors]``) scores
   w_r · E_r · V_r: its density weight, its mean error per Gaussian and its size in body
   vertices. The budget is shared in proportion to the scores (at most one densification
   per Gaussian; what a region cannot take goes to the others), so with equal error per
   Gaussian a region with weight 10 gains ten times the new Gaussians per vertex of a
   region with weight 1;
3. inside a region the Gaussians with the highest mean error densify, cloning if small and
   splitting if big, exactly as ADC does; pruning is ADC's.

Where the Gaussians carry a ``binding`` (triangle binding), a face never loses its last
Gaussian (binding_aware's rule, inherited). Without region labels the whole body is one
region; without any error sampled yet, the selection is ADC's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from avatarkit.body_models.regions import REGIONS
from avatarkit.densifiers.adc import ADC
from avatarkit.densifiers.base import DENSIFIERS, StepContext
from avatarkit.densifiers.binding_aware import BindingAware
from avatarkit.densifiers.ops import allot
from avatarkit.errors import AvatarkitError

#: Density weight of each region: eyes and lips ten times the skin's.
DEFAULT_WEIGHTS: dict[str, float] = {name: 1.0 for name in REGIONS} | {"eyes": 10.0, "lips": 10.0}


@DENSIFIERS.register("region_error")
class RegionError(BindingAware):
    @dataclass(frozen=True)
    class Config(ADC.Config):
        region_weights: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_WEIGHTS))

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        weights = dict(cfg.region_weights)
        unknown = sorted(set(weights) - set(REGIONS))
        if unknown:
            raise AvatarkitError(
                f"densifier 'region_error': region_weights has unknown region(s) {unknown}; known: {sorted(REGIONS)}"
            )
        bad = {k: v for k, v in weights.items() if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0}
        if bad:
            raise AvatarkitError(f"densifier 'region_error': region_weights must be numbers >= 0, got {bad}")
        self.weights = {REGIONS[k]: float(v) for k, v in weights.items()}  # label -> weight; absent: 1
        self.err_sum: Tensor | None = None  # [N]
        self.err_count: Tensor | None = None  # [N]

    def _accumulate(self, ctx: StepContext) -> None:
        super()._accumulate(ctx)
        n = len(ctx.gaussians)
        if self.err_sum is None or self.err_sum.shape[0] != n:
            dev = ctx.gaussians["means"].device
            self.err_sum, self.err_count = torch.zeros(n, device=dev), torch.zeros(n, device=dev)
        if ctx.error is None:
            return
        err = ctx.error.detach().float()
        err = err[None] if err.dim() == 2 else err  # [C or 1, H, W]
        H, W = err.shape[-2:]
        xy = ctx.means2d.detach().floor().long()  # [C, N, 2]; pixel i covers [i, i+1)
        x, y = xy[..., 0], xy[..., 1]  # [C, N]
        seen = (ctx.radii > 0).all(-1) & (x >= 0) & (x < W) & (y >= 0) & (y < H)  # [C, N]
        cam = torch.arange(x.shape[0], device=x.device)[:, None].expand_as(x)  # [C, N]
        cam = cam if err.shape[0] > 1 else torch.zeros_like(x)
        values = err[cam, y.clamp(0, H - 1), x.clamp(0, W - 1)] * seen  # [C, N]
        self.err_sum += values.sum(0)
        self.err_count += seen.sum(0).float()

    def _select(self, ctx: StepContext, grads: Tensor, big: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        if not self.err_count.any():
            return super()._select(ctx, grads, big)
        budget = int((grads >= self.cfg.grad_threshold).sum())
        err = self.err_sum / self.err_count.clamp_min(1)  # [N]
        labels = ctx.vertex_regions  # [V] or None
        if labels is None:
            region = torch.zeros(len(err), dtype=torch.long, device=err.device)  # [N]: one region
            size = torch.ones(1, device=err.device)
        else:
            labels = labels.long().to(err.device)
            region = labels[ctx.anchors.long().to(err.device)]  # [N]
            size = torch.bincount(labels, minlength=int(region.max()) + 1).float()  # [R] vertices
        R = size.shape[0]
        members = torch.bincount(region, minlength=R)  # [R]
        error_per_gaussian = torch.bincount(region, weights=err, minlength=R) / members.clamp_min(1)  # [R]
        weight = torch.tensor([self.weights.get(r, 1.0) for r in range(R)], device=err.device)  # [R]
        scores = weight * error_per_gaussian * size  # [R]
        quota = allot(budget, scores.tolist(), members.tolist())
        chosen = torch.zeros_like(big)
        for r, q in enumerate(quota):
            if q:
                idx = torch.where(region == r)[0]
                idx = idx[torch.argsort(grads[idx], descending=True, stable=True)]  # ties: larger gradient
                idx = idx[torch.argsort(err[idx], descending=True, stable=True)]
                chosen[idx[:q]] = True
        return chosen & ~big, chosen & big, err

    def protect(self, gaussians, drop: Tensor) -> Tensor:
        if "binding" not in gaussians.attrs:
            return drop
        return super().protect(gaussians, drop)

    def _reset_stats(self) -> None:
        super()._reset_stats()
        self.err_sum = self.err_count = None

    def state_dict(self):
        return super().state_dict() | {"err_sum": self.err_sum, "err_count": self.err_count}

    def load_state_dict(self, state):
        super().load_state_dict(state)
        self.err_sum, self.err_count = state["err_sum"], state["err_count"]
