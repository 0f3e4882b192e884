"""``densifier=mcmc`` with every deformer: a short run stays within ``cap_max`` and reaches it,
the loss carries the opacity and scale terms, and a relocated Gaussian deforms exactly as
its source — the binding of ``triangle_binding``, LBS weights from the canonical position —
with Eq. 9's extent in world space, whatever units the deformer stores scales in."""

import math

import pytest
import torch

from avatarkit.densifiers import DENSIFIERS
from avatarkit.densifiers.ops import covariances
from avatarkit.engine.trainer import Trainer
from builders import compose_run, fast

#: (method, deformer override): triangle binding, LBS with each weight source, pose
#: residuals and the tetrahedral cage.
CASES = {
    "triangle_binding": ("gaussianavatars", []),
    "lbs-nearest": ("gauhuman", []),
    "lbs-voxel": ("gart", []),
    # HUGS's stored variant: its triplane one decodes what MCMC edits, and is refused
    "lbs-triplane": ("gauhuman", ["deformer=hugs_per_gaussian", "deformer.init_count=0",
                                  "deformer.weights.resolution=32", "deformer.weights.prefit_steps=10"]),
    "pose_residual": ("gauhuman", ["deformer=pose_residual"]),
    "tet_cage": ("gauhuman", ["deformer=tet_cage"]),
}
STEPS, GROWN = 6, 7
#: Relocate and grow at steps 2 and 4, whatever the method's paper schedule.
SCHEDULE = [f"train.iterations={STEPS}", f"schedule.paper_iterations={STEPS}", "schedule.densify_from=1",
            f"schedule.densify_until={STEPS}", "schedule.densify_every=2", "++schedule.floors.densify_every=1"]  # fmt: skip


def eq9_scale_factor(o, n, min_opacity=0.005, n_max=51):
    """3DGS-MCMC's Eq. 9 (Kheradmand et al. 2024), written out: a Gaussian of opacity o split
    into N copies gives each o' = 1 − (1 − o)^(1/N) and scales s' = λ·s with
    λ = o / Σ_{i=1..N} Σ_{k=0..i−1} C(i−1, k)·(−1)^k·o'^(k+1)/√(k+1).
    With gsplat's (and avatarkit's) guards: N within [1, n_max], o' within
    [min_opacity, 1 − float32 ε] before the scale."""
    n = min(max(n, 1), n_max)
    new_o = 1.0 - (1.0 - o) ** (1.0 / n)
    new_o = min(max(new_o, min_opacity), 1.0 - 2.0**-23)
    denom = sum(math.comb(i - 1, k) * (-1) ** k * new_o ** (k + 1) / math.sqrt(k + 1)
                for i in range(1, n + 1) for k in range(i))  # fmt: skip
    return o / denom


@pytest.mark.parametrize("case", CASES)
def test_mcmc_trains_with_every_deformer_within_the_cap(case, tmp_path, monkeypatch):
    method, extra = CASES[case]
    cfg = compose_run([f"method={method}", *fast(method), *extra, "densifier=mcmc", *SCHEDULE])
    trainer = Trainer(cfg, tmp_path)
    g = trainer.avatar.gaussians
    n0 = len(g)
    cap = n0 + GROWN
    trainer.densifier = DENSIFIERS.build({**cfg["densifier"], "cap_max": cap})
    with torch.no_grad():
        g.params["opacities"][::5] = -8.0  # a fifth dead: relocated at step 2
    for _ in range(STEPS):
        stats = trainer.train_step()
        assert len(trainer.avatar.gaussians) <= cap
        assert math.isfinite(stats["loss"]) and stats["opacity_reg"] > 0 and stats["scale_reg"] > 0
    assert len(trainer.avatar.gaussians) == cap

    # One more relocation, watched: dead rows become copies of the drawn sources.
    g = trainer.avatar.gaussians
    with torch.no_grad():
        g.params["opacities"][1::4] = -8.0
    dead = torch.where(torch.sigmoid(g["opacities"].detach()).flatten() <= 0.005)[0]
    alive = torch.where(torch.sigmoid(g["opacities"].detach()).flatten() > 0.005)[0]
    stored = {k: v.clone() for k, v in g.tensors().items()}
    body_out, _ = trainer._posed(trainer.frames[0].timestep)
    with torch.no_grad():
        before = trainer.avatar.deformer(g, body_out)
        draws, multinomial = [], torch.multinomial
        monkeypatch.setattr(torch, "multinomial", lambda *a, **k: draws.append(multinomial(*a, **k)) or draws[-1])
        rows, _ = trainer.densifier.relocate(g)
        assert torch.equal(rows, dead)
        after = trainer.avatar.deformer(g, body_out)
    sources = alive[draws[0]]
    for key in g.attrs:  # the binding, where there is one
        assert torch.equal(g[key][dead], stored[key][sources]), key
    assert torch.allclose(after.means[dead], after.means[sources], atol=1e-6)
    assert torch.allclose(after.means[sources], before.means[sources], atol=1e-6)
    cov_before, cov_after = before.covariances(), after.covariances()
    assert torch.allclose(cov_after[dead], cov_after[sources], rtol=1e-5, atol=1e-5 * float(cov_after.abs().max()))
    # The world-space extent of every source shrinks by Eq. 9's factor (covariance by its square).
    drawn = sources.unique()
    copies = torch.bincount(sources, minlength=len(g))[drawn] + 1
    o = torch.sigmoid(stored["opacities"][drawn]).flatten()
    factor = torch.tensor([eq9_scale_factor(float(o_m), int(n_m)) for o_m, n_m in zip(o, copies)])
    expected = factor[:, None, None].to(cov_before) ** 2 * cov_before[drawn]
    assert torch.allclose(cov_after[drawn], expected, rtol=1e-4, atol=1e-4 * float(expected.abs().max()))
