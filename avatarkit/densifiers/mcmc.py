"""3DGS as Markov chain Monte Carlo (Kheradmand et al., NeurIPS 2024), as gsplat's
``MCMCStrategy``: a Gaussian budget ``cap_max`` instead of clone/split/prune.

Every ``schedule.densify_every`` steps strictly between ``densify_from`` and ``densify_until``:

1. relocation: every Gaussian of opacity ≤ ``min_opacity`` becomes a copy of a live one,
   drawn with probability ∝ opacity (with replacement); a source drawn N−1 times and its
   N−1 copies share its opacity and extent (Eq. 9, :func:`ops.relocated`);
2. growth: ``int((1 + growth)·n)`` capped at ``cap_max``, new Gaussians drawn the same way
   from all of them and appended.

After every step, positions move by Σ·z·``noise_lr``·lr_means·σ(−k(o − t)), z ~ N(0, I),
in world units: an SGLD step that leaves opaque Gaussians where they are. The opacity and
scale regularisers are loss terms (:meth:`regularisers`).

Everything is done in the Gaussians' own parameter space. A copy takes every attribute of
its source (the parent face of ``triangle_binding`` included); LBS deformers derive
skinning weights from the canonical position, so a copy skins as its source. Scales are
multiplied by Eq. 9's factor, which is the same in face-local units (world scale
k·exp(s)) as in world units. The noise's formula is not scale-free (Σ·lr is a length
cubed), so it is evaluated in world units and mapped back: with u the world length of a
stored unit (:func:`world_units`: k for ``triangle_binding``, 1 for canonical Gaussians),
Σ_world = u²·Σ, lr_world = u·lr and a world step is u times a stored one, so the stored
step is u²·Σ·z·noise_lr·lr·gate. For ``triangle_binding``'s offset parameterisation
(world = k·R·local + T) this is gsplat's world-space noise exactly, in distribution; for
its barycentric one, whose (u, v, h) are not frame coordinates, it is an approximation.

Deliberate differences from gsplat (``gsplat/strategy/mcmc.py``, ``ops.py``): the Adam
moments of every row a relocation or growth writes or changes are zeroed — the relocated
rows (gsplat keeps the dead Gaussian's moments there), and the growth's sources, whose
opacity and scale change (the paper's code resets them, gsplat keeps them); a set larger
than ``cap_max`` is refused instead of never growing.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from avatarkit.checks import check_range
from avatarkit.densifiers.base import DENSIFIERS, Densifier, StepContext, require_stored
from avatarkit.densifiers.ops import binomials, covariances, overwrite_rows, relocated
from avatarkit.errors import AvatarkitError
from avatarkit.gaussians import GaussianSet

#: torch.multinomial draws from at most this many categories.
MULTINOMIAL_LIMIT = 2**24


@DENSIFIERS.register("mcmc")
class MCMC(Densifier):
    @dataclass(frozen=True)
    class Config:
        cap_max: int = 1_000_000  # the most Gaussians
        growth: float = 0.05  # n → int((1 + growth)·n) per refinement, up to cap_max
        min_opacity: float = 0.005  # relocate at or below; also the floor of a copy's opacity
        n_max: int = 51  # copies per source that Eq. 9 resolves (binomial table size)
        noise_lr: float = 5e5  # × the current means lr; 0: no noise
        noise_opacity_k: float = 100.0  # gate σ(−k(o − t)): 3DGS-MCMC's σ(k((1 − o) − 0.995))
        noise_opacity_t: float = 0.005
        opacity_reg: float = 0.01  # λ·mean(σ(opacity logits))
        scale_reg: float = 0.01  # λ·mean(exp(log-scales)), in the stored units

    def __init__(self, cfg: Config):
        super().__init__(cfg)
        _check(cfg)
        self.binoms = binomials(cfg.n_max)  # [n_max, n_max]

    def check(self, gaussians: GaussianSet) -> None:
        require_stored(gaussians, ("quats", "scales", "opacities"), "densifier 'mcmc' relocates and perturbs stored "
                       "rotations, scales and opacities")  # fmt: skip

    def step_post_backward(self, ctx: StepContext) -> None:
        g, s, step = ctx.gaussians, ctx.schedule, ctx.step
        if len(g) > self.cfg.cap_max:
            raise AvatarkitError(f"densifier.cap_max={self.cfg.cap_max} is below the {len(g)} Gaussians the run has; "
                                 f"raise it or start with fewer Gaussians")  # fmt: skip
        unit = world_units(ctx)  # [N]
        if s.densifies(step) and len(g):
            rows, sources = self.relocate(g)
            unit[rows] = unit[sources]
            unit = torch.cat([unit, unit[self.grow(g)]])
        if self.cfg.noise_lr:
            self.inject_noise(g, unit)

    def relocate(self, g: GaussianSet) -> tuple[Tensor, Tensor]:
        """Moves every dead Gaussian onto a live one drawn by opacity.

        Returns:
            (the rows rewritten, the source of each). [D] long each
        """
        opacity = torch.sigmoid(g["opacities"].detach()).flatten()  # [N]
        dead = opacity <= self.cfg.min_opacity
        alive = torch.where(~dead)[0]
        rows = torch.where(dead)[0]
        if not len(rows) or not len(alive):
            return rows[:0], rows[:0]
        sources = alive[torch.multinomial(opacity[alive], len(rows), replacement=True)]  # [D]
        overwrite_rows(g, rows, self._share(g, sources))
        return rows, sources

    def grow(self, g: GaussianSet) -> Tensor:
        """Appends ``growth``·n copies (up to ``cap_max``) of Gaussians drawn by opacity.

        Returns:
            The source of each newcomer, in order. [A] long
        """
        n = len(g)
        add = max(0, min(self.cfg.cap_max, int((1 + self.cfg.growth) * n)) - n)
        if not add:
            return torch.zeros(0, dtype=torch.long, device=g["means"].device)
        opacity = torch.sigmoid(g["opacities"].detach()).flatten()  # [N]
        sources = torch.multinomial(opacity, add, replacement=True)  # [A]
        g.extend(self._share(g, sources))
        return sources

    def _share(self, g: GaussianSet, sources: Tensor) -> dict[str, Tensor]:
        """Gives each drawn source Eq. 9's opacity and scale for itself and its copies
        (fresh moments, in place) and returns one copy per draw. [len(sources), ...]"""
        t = g.tensors()
        drawn = sources.unique()
        copies = torch.bincount(sources, minlength=len(g))[drawn] + 1  # N per distinct source
        o, s = relocated(torch.sigmoid(t["opacities"][drawn]).flatten(), t["scales"][drawn].exp(), copies,
                         self.binoms, self.cfg.min_opacity)  # fmt: skip
        shared = {k: v[drawn].clone() for k, v in t.items()}
        shared["opacities"] = torch.logit(o).reshape(shared["opacities"].shape).to(t["opacities"])
        shared["scales"] = s.log()
        overwrite_rows(g, drawn, shared)
        return {k: v[sources].clone() for k, v in g.tensors().items()}

    def inject_noise(self, g: GaussianSet, unit: Tensor) -> None:
        """means += u²·Σ·z·noise_lr·lr_means·σ(−k(o − t)), z ~ N(0, I), in place, with Σ
        and lr in stored units and u the world length of one stored unit: gsplat's
        world-space noise, expressed in the stored space.

        Args:
            g: the set.
            unit: u of each Gaussian (:func:`world_units`). [N]
        """
        if g.optimizer is None:
            raise AvatarkitError("densifier 'mcmc' scales its noise by the means lr: the set has no optimiser")
        lr = next(group["lr"] for group in g.optimizer.param_groups if group["name"] == "means")
        t, k, t0 = g.tensors(), self.cfg.noise_opacity_k, self.cfg.noise_opacity_t
        cov = covariances(t["quats"], t["scales"])  # [N, 3, 3]
        gate = torch.sigmoid(-k * (torch.sigmoid(t["opacities"]).flatten() - t0))  # [N]
        z = torch.randn_like(t["means"]) * (gate * unit.to(gate) ** 2)[:, None] * (self.cfg.noise_lr * lr)  # [N, 3]
        with torch.no_grad():
            g.params["means"].add_((cov @ z[..., None]).squeeze(-1))

    def regularisers(self, gaussians: GaussianSet) -> dict[str, Tensor]:
        terms = {}
        if self.cfg.opacity_reg:
            terms["opacity_reg"] = self.cfg.opacity_reg * torch.sigmoid(gaussians["opacities"]).mean()
        if self.cfg.scale_reg:
            terms["scale_reg"] = self.cfg.scale_reg * gaussians["scales"].exp().mean()
        return terms


def world_units(ctx: StepContext) -> Tensor:
    """World length of one stored unit for each Gaussian, from this step's render: the
    geometric mean of world scale ÷ stored scale (1 for canonical Gaussians under a rigid
    skin, the face scale k for ``triangle_binding``). [N]"""
    world = ctx.world_scales.detach().clamp_min(1e-30).log().mean(-1)  # [N]
    return torch.exp(world - ctx.gaussians["scales"].detach().mean(-1))


def _check(cfg: MCMC.Config) -> None:
    """Refuses settings out of range, naming the key."""
    check_range("densifier.cap_max", cfg.cap_max, 1, MULTINOMIAL_LIMIT, integer=True, why="torch.multinomial's limit")
    check_range("densifier.n_max", cfg.n_max, 1, integer=True)
    check_range("densifier.min_opacity", cfg.min_opacity, 0, 1, open_low=True, open_high=True)
    for key in ("growth", "noise_lr", "noise_opacity_k", "opacity_reg", "scale_reg"):
        check_range(f"densifier.{key}", getattr(cfg, key), 0)
    check_range("densifier.noise_opacity_t", cfg.noise_opacity_t)
