"""3DGS adaptive density control: clone small and split large high-gradient Gaussians,
prune transparent and oversized ones, reset opacity on a schedule.

Children are sampled in the Gaussians' own parameter space (canonical or face-local),
where the stored log-scale and quaternion describe the Gaussian's extent exactly, so the
same code serves free and bound Gaussians.

The other densifiers are this one with some steps replaced (the hooks ``_select``,
``_clones``, ``_merges``, ``_extra_prune`` and ``protect``); the order of one densification
is fixed here:

1. ``_select`` picks the clones and splits from the original set, a cap trims them;
2. clones, split children and merged Gaussians (if any) are appended, in that order;
3. split parents, merged pairs and pruned Gaussians are removed together, after
   ``protect`` had its veto. Survivors keep their order; newcomers follow them.

A schedule with its own pruning clock (``Schedule.prune_every``, GART) also prunes alone,
between densifications and after the last. Size thresholds are fractions of the camera
extent, or of a fixed length (``extent``: HUGS's ``densify_extent`` 1.0, GART's 0.5).
Densification starts strictly after ``densify_from``, as in every official code and gsplat.
Screen-size pruning (``max_screen_size``) is what the 3DGS paper describes; in the code of
3DGS, GaussianAvatars, HUGS and GauHuman it never fires (``densification_postfix`` zeroes
``max_radii2D`` before the prune reads it), so it is 0 unless set.

Compared with gsplat's ``DefaultStrategy`` (1.5.3, which tests/densifiers compare against on
identical inputs): the mean-gradient threshold is inclusive here (3DGS's ``>=``, gsplat
``>``); pixel gradients are scaled to NDC by (W/2, H/2) only, where gsplat
also multiplies by the number of cameras in the batch, because its loss averages over them
(the trainer here renders one camera a step, so the two agree); clone/split size and
world-size pruning use the rendered world-space scales (gsplat the stored ``exp(scales)``),
and world size is judged before the split, so split children are never pruned for size in
the step that made them (gsplat prunes a child still over the limit); screen-size pruning
counts pixels (``max_screen_size``) where gsplat's optional rule uses a fraction of the
image and is off by default; world-size pruning starts after ``prune_big_after`` (gsplat:
after ``reset_every``). gsplat 1.5.3's periodic opacity reset never fires
(``step % reset_every == 0 & step > 0`` is a chained comparison that is always false);
the reset here does.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from avatarkit.densifiers.base import DENSIFIERS, Densifier, StepContext, require_stored
from avatarkit.densifiers.ops import split_children, within_budget
from avatarkit.gaussians import inverse_sigmoid


@DENSIFIERS.register("adc")
class ADC(Densifier):
    @dataclass(frozen=True)
    class Config:
        grad_threshold: float = 2e-4  # on the NDC-space mean gradient, as 3DGS
        percent_dense: float = 0.01  # clone below / split above this × extent
        prune_opacity: float = 0.005
        max_screen_size: float = 0.0  # pixels (3DGS paper: 20); 0 disables. 3DGS-family code never fires it (module doc)
        max_world_size: float = 0.1  # × extent; 0 disables world-size pruning
        reset_opacity: float = 0.01  # opacity cap of the periodic reset; 0 disables the reset
        split_children: int = 2
        split_shrink: float = 1.6
        max_gaussians: int = 0  # 0: no cap
        extent: float = 0.0  # > 0: size thresholds relative to this instead of the camera extent

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        self.grad_sum: Tensor | None = None  # [N]
        self.count: Tensor | None = None  # [N]
        self.max_radii: Tensor | None = None  # [N]

    def _extent(self, ctx: StepContext) -> float:
        """The length that ``percent_dense`` and ``max_world_size`` are fractions of."""
        return self.cfg.extent or ctx.extent

    def step_post_backward(self, ctx: StepContext) -> None:
        self._accumulate(ctx)
        s, step = ctx.schedule, ctx.step
        grow, prune = s.densifies(step), s.prunes(step)
        if (grow or prune) and len(ctx.gaussians):
            self._densify_and_prune(ctx, grow, prune)
        if s.resets_opacity(step) and self.cfg.reset_opacity > 0:
            g = ctx.gaussians
            cap = inverse_sigmoid(torch.tensor(self.cfg.reset_opacity, device=g["opacities"].device)).to(g["opacities"])
            g.reset("opacities", torch.minimum(g["opacities"].detach(), cap))

    def _accumulate(self, ctx: StepContext) -> None:
        n = len(ctx.gaussians)
        if self.grad_sum is None or self.grad_sum.shape[0] != n:
            dev = ctx.gaussians["means"].device
            self.grad_sum, self.count, self.max_radii = (torch.zeros(n, device=dev) for _ in range(3))
        grad = ctx.means2d.grad  # [C, N, 2] in pixels
        if grad is None:
            return
        # Pixel gradients to NDC units, the space 3DGS's threshold is stated in.
        scale = torch.tensor([ctx.width / 2, ctx.height / 2], dtype=grad.dtype, device=grad.device)
        norms = (grad.detach() * scale).norm(dim=-1)  # [C, N]
        visible = (ctx.radii > 0).all(-1)  # [C, N]
        self.grad_sum += (norms * visible).sum(0).float()
        self.count += visible.sum(0).float()
        radius = ctx.radii.max(-1).values.float().amax(0)  # [N]
        self.max_radii = torch.maximum(self.max_radii, radius)

    def _densify_and_prune(self, ctx: StepContext, grow: bool, prune: bool) -> None:
        """Grows (clone, split, merge) and/or prunes; statistics restart after growth and
        follow the survivors after a prune alone (GART's ``prune_points``)."""
        g = ctx.gaussians
        n0 = len(g)
        remove = torch.zeros(n0, dtype=torch.bool, device=g["means"].device)  # [N]
        opacities = ctx.attributes["opacities"]  # [N, 1] logits
        if grow:
            remove, added = self._grow(ctx)
            opacities = torch.cat([opacities, added], 0)
        grown = len(g) - n0
        if prune:
            radii = torch.cat([self.max_radii, self.max_radii.new_zeros(grown)])
            remove |= self._prune_mask(ctx, radii, opacities)
            extra = self._extra_prune(ctx)
            if extra is not None:
                remove |= extra
        keep = ~self.protect(g, remove)
        g.keep(keep)
        if grow:
            self._reset_stats()
        else:
            self.grad_sum, self.count, self.max_radii = self.grad_sum[keep], self.count[keep], self.max_radii[keep]

    def _grow(self, ctx: StepContext) -> tuple[Tensor, Tensor]:
        """Appends clones, split children and merged Gaussians.

        Returns:
            The originals that leave (split parents, merged pairs), padded to the grown set
            [N'] bool, and the newcomers' opacity logits (copies of their parents', as HUGS
            keeps its decoded ``opacity_tmp``) [N' - N, 1].
        """
        g = ctx.gaussians
        grads = self.grad_sum / self.count.clamp_min(1)  # [N]
        big = ctx.world_scales.detach().amax(-1) > self.cfg.percent_dense * self._extent(ctx)  # [N]
        clone, split, priority = self._select(ctx, grads, big)
        if self.cfg.max_gaussians:
            room = max(self.cfg.max_gaussians - len(g), 0)
            clone, split = within_budget(priority, clone, split, room, self.cfg.split_children - 1)
        n0 = len(g)
        parents = ctx.attributes
        merged, merged_away = self._merges(ctx, parents, grads, big, clone | split)
        added = [self._clones(parents, clone), self._split_children(parents, split), *([merged] if merged else [])]
        stored = (*g.params, *g.attrs)
        for new in added:
            g.extend({k: new[k] for k in stored})
        opacities = torch.cat([new["opacities"] for new in added], 0)
        return torch.cat([split | merged_away, split.new_zeros(len(g) - n0)]), opacities

    def _select(self, ctx: StepContext, grads: Tensor, big: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Which Gaussians clone and which split (disjoint), and who goes first under a cap.

        Args:
            ctx: this step's context (the original set).
            grads: mean NDC-space gradient norm of each Gaussian since the last densification. [N]
            big: world size above ``percent_dense`` × extent. [N] bool

        Returns:
            (clone, split, priority), each [N].
        """
        del ctx
        hot = grads >= self.cfg.grad_threshold
        return hot & ~big, hot & big, grads

    def _clones(self, parents: dict[str, Tensor], mask: Tensor) -> dict[str, Tensor]:
        """The copies made for masked parents (3DGS: exact copies). [M, ...]"""
        return {k: v[mask] for k, v in parents.items()}

    def _split_children(self, parents: dict[str, Tensor], mask: Tensor) -> dict[str, Tensor]:
        """``split_children`` children per masked parent, drawn from it, scale ÷ ``split_shrink``. [n·M, ...]"""
        return split_children(parents, mask, self.cfg.split_children, self.cfg.split_shrink)

    def _merges(
        self, ctx: StepContext, parents: dict[str, Tensor], grads: Tensor, big: Tensor, busy: Tensor
    ) -> tuple[dict[str, Tensor] | None, Tensor]:
        """Gaussians that replace merged pairs, and the originals they replace.

        Args:
            ctx: this step's context (the original set).
            parents: the original set's tensors. [N, ...]
            grads, big: as for :meth:`_select`. [N]
            busy: Gaussians already cloning or splitting. [N] bool

        Returns:
            (new Gaussians or None, originals removed [N] bool). ADC merges nothing.
        """
        del ctx, parents, grads, big
        return None, torch.zeros_like(busy)

    def _extra_prune(self, ctx: StepContext) -> Tensor | None:
        """Further Gaussians of the grown set to remove, or None. [N'] bool"""
        del ctx
        return None

    def _prune_mask(self, ctx: StepContext, max_radii: Tensor, opacities: Tensor) -> Tensor:
        """Gaussians of the grown set to remove: faint, and (late enough) too big.

        Args:
            ctx: this step's context.
            max_radii: largest screen radius of each, 0 for newcomers. [N']
            opacities: opacity logit of each. [N', 1]
        """
        g = ctx.gaussians
        prune = torch.sigmoid(opacities).squeeze(-1) < self.cfg.prune_opacity  # [N']
        if ctx.step > ctx.schedule.prune_big_after:
            if self.cfg.max_screen_size:
                prune |= max_radii > self.cfg.max_screen_size
            if self.cfg.max_world_size:
                # World sizes of newcomers equal their parents' (clones) or less (splits).
                world = ctx.world_scales.detach().amax(-1)
                n_new = len(g) - world.shape[0]
                world = torch.cat([world, world.new_zeros(n_new)])
                prune |= world > self.cfg.max_world_size * self._extent(ctx)
        return prune

    def check(self, gaussians) -> None:
        # The veto is what needs more than parameters (binding_aware: faces); try it on no removal.
        self.protect(gaussians, torch.zeros(len(gaussians), dtype=torch.bool, device=gaussians["means"].device))
        if self.cfg.reset_opacity > 0:
            require_stored(gaussians, ("opacities",), "densifier.reset_opacity > 0 caps stored opacities")

    def protect(self, gaussians, drop: Tensor) -> Tensor:
        """Final removal mask; subclasses veto removals that would break their invariants."""
        del gaussians
        return drop

    def _reset_stats(self) -> None:
        self.grad_sum = self.count = self.max_radii = None

    def state_dict(self):
        return {"grad_sum": self.grad_sum, "count": self.count, "max_radii": self.max_radii}

    def load_state_dict(self, state):
        self.grad_sum, self.count, self.max_radii = state["grad_sum"], state["count"], state["max_radii"]
