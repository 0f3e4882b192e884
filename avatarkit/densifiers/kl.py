"""GauHuman's densifier: 3DGS clone/split gated by the KL divergence to the nearest
neighbour, merging of near-duplicate small Gaussians, pruning far from the body.

For each Gaussian i with nearest neighbour j (by mean), KL_i = KL(N_i ‖ N_j) with
covariances from the stored quaternions and ``exp(scales)``:

- a high-gradient Gaussian clones (small) or splits (big) only if KL_i > ``kl_split``;
- a small high-gradient Gaussian with KL_i < ``kl_merge`` merges with j into one Gaussian
  at the mean of their positions, colours and opacity logits, with i's rotation and i's
  scale ÷ ``merge_scale``;
- after growth, Gaussians farther than ``max_body_distance`` from every canonical body
  vertex are pruned (skipped where the Gaussians are face-local: no canonical mesh).

As GauHuman's code does, a clone is drawn from its parent's Gaussian (same scale), not
copied in place. Differences from that code, on purpose: every rule is evaluated once on
the set before growth (the code evaluates split after clone and merge after both, and
reads the merge gradients at indices shifted by the split's removals); a Gaussian takes
part in one operation at most, so a mutual nearest pair merges once, not twice; where the
Gaussians carry a ``binding`` (face-local), neighbours are searched within the same face,
since means in different face frames are not comparable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from avatarkit.densifiers.adc import ADC
from avatarkit.densifiers.base import DENSIFIERS, StepContext, require_stored
from avatarkit.densifiers.ops import gaussian_kl, nearest_distance, nearest_other, sample_in


@DENSIFIERS.register("kl")
class KLDensifier(ADC):
    @dataclass(frozen=True)
    class Config(ADC.Config):
        kl_split: float = 0.4  # clone/split only above this KL to the nearest neighbour
        kl_merge: float = 0.1  # merge small high-gradient Gaussians below this KL
        merge_scale: float = 0.8  # merged scale = first's scale ÷ this
        max_body_distance: float = 0.05  # metres to the nearest canonical body vertex; 0 disables
        clone_sample: bool = True  # clone drawn from the parent (GauHuman), not copied (3DGS)

    def _select(self, ctx: StepContext, grads: Tensor, big: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        clone, split, priority = super()._select(ctx, grads, big)
        self._kl, self._partner = self._neighbour_kl(ctx.attributes)
        apart = self._kl > self.cfg.kl_split  # [N]
        return clone & apart, split & apart, priority

    def check(self, gaussians) -> None:
        super().check(gaussians)
        require_stored(gaussians, ("quats", "scales", "opacities"), "densifier 'kl' merges stored rotations, "
                       "scales and opacities")  # fmt: skip

    def _neighbour_kl(self, t: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """KL of each Gaussian to its nearest neighbour (inf without one), and that neighbour. [N]"""
        partner, _ = nearest_other(t["means"], t.get("binding"))  # [N]
        kl = torch.full(partner.shape, math.inf, device=partner.device)
        has = partner >= 0
        i, j = torch.where(has)[0], partner[has]
        mu, q, s = t["means"], t["quats"], t["scales"]
        kl[has] = gaussian_kl(mu[i], q[i], s[i], mu[j], q[j], s[j])
        return kl, partner

    def _clones(self, parents: dict[str, Tensor], mask: Tensor) -> dict[str, Tensor]:
        copies = super()._clones(parents, mask)
        if self.cfg.clone_sample:
            copies["means"] = sample_in(copies)
        return copies

    def _merges(self, ctx, parents, grads, big, busy):
        del ctx
        hot_small = (grads >= self.cfg.grad_threshold) & ~big & (self._kl < self.cfg.kl_merge) & ~busy
        first, second = [], []
        used, partner = busy.tolist(), self._partner.tolist()
        for i in torch.where(hot_small)[0].tolist():  # in index order, each Gaussian once
            j = partner[i]
            if not used[i] and not used[j]:
                first.append(i)
                second.append(j)
                used[i] = used[j] = True
        away = torch.zeros_like(busy)
        if not first:
            return None, away
        a, b = torch.tensor(first, device=busy.device), torch.tensor(second, device=busy.device)
        away[a] = away[b] = True
        merged = {k: v[a].clone() for k, v in parents.items()}  # the first's rotation and attributes
        for k in ("means", "opacities", "sh_dc", "sh_rest"):
            if k in parents:
                merged[k] = (parents[k][a] + parents[k][b]) / 2
        merged["scales"] = parents["scales"][a] - math.log(self.cfg.merge_scale)
        return merged, away

    def _extra_prune(self, ctx: StepContext) -> Tensor | None:
        body = ctx.canonical_vertices
        if body is None or not self.cfg.max_body_distance:
            return None
        means = ctx.gaussians["means"].detach()  # [N', 3]
        return nearest_distance(means, body.detach()) > self.cfg.max_body_distance
