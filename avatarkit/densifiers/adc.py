"""3DGS adaptive density control: clone small and split large high-gradient Gaussians,
prune transparent and oversized ones, reset opacity on a schedule.

Children are sampled in the Gaussians' own parameter space (canonical or face-local),
where the stored log-scale and quaternion describe the Gaussian's extent exactly, so the
same code serves free and bound Gaussians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from avatarkit.densifiers.base import DENSIFIERS, Densifier, StepContext
from avatarkit.gaussians import inverse_sigmoid
from avatarkit.rotations import quat_to_rotmat


@DENSIFIERS.register("adc")
class ADC(Densifier):
    @dataclass(frozen=True)
    class Config:
        grad_threshold: float = 2e-4  # on the NDC-space mean gradient, as 3DGS
        percent_dense: float = 0.01  # clone below / split above this × extent
        prune_opacity: float = 0.005
        max_screen_size: float = 20.0  # pixels; 0 disables screen-size pruning
        max_world_size: float = 0.1  # × extent; 0 disables world-size pruning
        reset_opacity: float = 0.01
        split_children: int = 2
        split_shrink: float = 1.6
        max_gaussians: int = 0  # 0: no cap

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        self.grad_sum: Tensor | None = None  # [N]
        self.count: Tensor | None = None  # [N]
        self.max_radii: Tensor | None = None  # [N]

    def step_post_backward(self, ctx: StepContext) -> None:
        self._accumulate(ctx)
        s, step = ctx.schedule, ctx.step
        if s.densify_from <= step < s.densify_until and step % s.densify_every == 0:
            self._densify_and_prune(ctx)
        if s.opacity_reset_every and step % s.opacity_reset_every == 0 and step < s.densify_until:
            g = ctx.gaussians
            cap = inverse_sigmoid(torch.tensor(self.cfg.reset_opacity)).to(g["opacities"])
            g.reset("opacities", torch.minimum(g["opacities"].detach(), cap))

    def _accumulate(self, ctx: StepContext) -> None:
        n = len(ctx.gaussians)
        if self.grad_sum is None or self.grad_sum.shape[0] != n:
            self.grad_sum, self.count, self.max_radii = torch.zeros(n), torch.zeros(n), torch.zeros(n)
        grad = ctx.means2d.grad  # [C, N, 2] in pixels
        if grad is None:
            return
        # Pixel gradients to NDC units, the space 3DGS's threshold is stated in.
        scale = torch.tensor([ctx.width / 2, ctx.height / 2], dtype=grad.dtype)
        norms = (grad.detach() * scale).norm(dim=-1)  # [C, N]
        visible = (ctx.radii > 0).all(-1)  # [C, N]
        self.grad_sum += (norms * visible).sum(0).float()
        self.count += visible.sum(0).float()
        radius = ctx.radii.max(-1).values.float().amax(0)  # [N]
        self.max_radii = torch.maximum(self.max_radii, radius)

    def _densify_and_prune(self, ctx: StepContext) -> None:
        g = ctx.gaussians
        grads = self.grad_sum / self.count.clamp_min(1)  # [N]
        big = ctx.world_scales.detach().amax(-1) > self.cfg.percent_dense * ctx.extent  # [N]
        hot = grads >= self.cfg.grad_threshold
        if self.cfg.max_gaussians:
            room = max(self.cfg.max_gaussians - len(g), 0)
            hot &= _top(grads, hot, room)
        clone, split = hot & ~big, hot & big
        n0 = len(g)
        parents = g.tensors()
        g.extend({k: v[clone] for k, v in parents.items()})
        g.extend(self._split_children(parents, split))
        grown = len(g) - n0
        remove = torch.cat([split, torch.zeros(grown, dtype=torch.bool)])  # originals of splits
        prune = self._prune_mask(ctx, torch.cat([self.max_radii, torch.zeros(grown)]))
        g.keep(~self.protect(g, remove | prune))
        self.grad_sum = self.count = self.max_radii = None

    def _split_children(self, parents: dict[str, Tensor], mask: Tensor) -> dict[str, Tensor]:
        n = self.cfg.split_children
        sel = {k: v[mask].repeat_interleave(n, 0) for k, v in parents.items()}
        std = sel["scales"].exp()  # [M, 3]
        offset = (quat_to_rotmat(sel["quats"]) @ (torch.randn_like(std) * std)[..., None]).squeeze(-1)
        sel["means"] = sel["means"] + offset  # [M, 3]
        sel["scales"] = sel["scales"] - math.log(self.cfg.split_shrink * n / 2)
        return sel

    def _prune_mask(self, ctx: StepContext, max_radii: Tensor) -> Tensor:
        g = ctx.gaussians
        prune = torch.sigmoid(g["opacities"].detach()).squeeze(-1) < self.cfg.prune_opacity  # [N]
        if ctx.step > ctx.schedule.prune_big_after:
            if self.cfg.max_screen_size:
                prune |= max_radii > self.cfg.max_screen_size
            if self.cfg.max_world_size:
                # World sizes of newcomers equal their parents' (clones) or less (splits).
                world = ctx.world_scales.detach().amax(-1)
                n_new = len(g) - world.shape[0]
                world = torch.cat([world, torch.zeros(n_new)])
                prune |= world > self.cfg.max_world_size * ctx.extent
        return prune

    def protect(self, gaussians, drop: Tensor) -> Tensor:
        """Final removal mask; subclasses veto removals that would break their invariants."""
        del gaussians
        return drop

    def state_dict(self):
        return {"grad_sum": self.grad_sum, "count": self.count, "max_radii": self.max_radii}

    def load_state_dict(self, state):
        self.grad_sum, self.count, self.max_radii = state["grad_sum"], state["count"], state["max_radii"]


def _top(values: Tensor, mask: Tensor, k: int) -> Tensor:
    """The ``k`` largest ``values`` among ``mask`` (all of them when fewer)."""
    if mask.sum() <= k:
        return mask
    keep = torch.zeros_like(mask)
    idx = torch.where(mask)[0]
    keep[idx[values[idx].topk(k).indices]] = True
    return keep
