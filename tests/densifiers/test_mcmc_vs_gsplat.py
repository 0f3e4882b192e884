"""``mcmc`` against gsplat's ``MCMCStrategy`` (1.5.3, CPU) on identical inputs: one
refinement (relocation + growth) and the noise of the same step, under the same seed.

gsplat's Python runs on CPU except two CUDA calls, replaced here: ``compute_relocation``
by Eq. 9 transcribed from the paper (``eq9`` of test_mcmc.py; gsplat 1.5.3's kernel has
no floor inside, the inputs keep every new opacity above ``min_opacity`` so its later
clamp and 1.6's earlier one agree) and ``quat_scale_to_covar_preci`` by gsplat's own
PyTorch implementation. Both draw sources with ``torch.multinomial`` and noise with one
``randn_like`` in the same order, so every row agrees. Deliberate difference (module
docstring of ``mcmc``): Adam moments are zeroed at the relocated rows and at the growth's
sources as well, where gsplat keeps them.
"""

import pytest
import torch

from avatarkit.densifiers import Schedule, StepContext
from avatarkit.gaussians import GaussianSet
from densify_fixtures import build
from test_mcmc import eq9

N, LR, CAP = 200, 1e-3, 205
DEAD = list(range(0, N, 9))  # 23 dead, of 200
FAINT = [i for i in range(4, N, 10) if i not in DEAD]


def inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    opacity = torch.randn(N, 1, generator=g).clamp(-2.5, 2.5)  # 0.08–0.92: Eq. 9 stays over the floor
    opacity[DEAD] = -7.0  # 9e-4
    opacity[FAINT] = -3.5  # 0.03: alive, and the noise gate σ(−100(o − 0.005)) ≈ 0.08 is open
    params = {
        "means": torch.randn(N, 3, generator=g),
        "quats": torch.randn(N, 4, generator=g),
        "scales": torch.randn(N, 3, generator=g) * 0.5 - 3,
        "opacities": opacity,
        "sh_dc": torch.randn(N, 1, 3, generator=g),
        "sh_rest": torch.randn(N, 3, 3, generator=g),
    }
    moments = {k: (torch.randn(v.shape, generator=g), torch.rand(v.shape, generator=g)) for k, v in params.items()}
    return params, moments


def with_moments(optimizer, param, moments):
    m, v = moments
    optimizer.state[param] = {"step": torch.tensor(1.0), "exp_avg": m.clone(), "exp_avg_sq": v.clone()}


def run_ours(params, moments, step, monkeypatch):
    """Our step; also returns the rows ``torch.multinomial`` drew (relocation, growth)."""
    draws, multinomial = [], torch.multinomial
    monkeypatch.setattr(torch, "multinomial", lambda *a, **k: draws.append(multinomial(*a, **k)) or draws[-1])
    gs = GaussianSet(params)
    opt = gs.make_optimizer({k: LR for k in params})
    for k, p in gs.params.items():
        with_moments(opt, p, moments[k])
    schedule = Schedule(densify_from=1, densify_until=100, densify_every=2, opacity_reset_every=0, prune_big_after=0)
    world = gs["scales"].detach().exp()
    ctx = StepContext(step=step, gaussians=gs, means2d=torch.zeros(1, N, 2), radii=torch.ones(1, N, 2),
                      world_scales_of=lambda: world, width=64, height=64, extent=1.0,
                      schedule=schedule)  # fmt: skip
    torch.manual_seed(step)
    build("mcmc", cap_max=CAP).step_post_backward(ctx)
    monkeypatch.setattr(torch, "multinomial", multinomial)
    return {k: p.detach() for k, p in gs.params.items()}, {k: opt.state[p] for k, p in gs.params.items()}, draws


def paper_relocation(opacities, scales, ratios, binoms, min_opacity=0.005):
    """Stands in for gsplat 1.5.3's CUDA ``compute_relocation``: Eq. 9 without a floor."""
    n_max = binoms.shape[0]
    pairs = [eq9(float(o), min(max(int(r), 1), n_max), 0.0) for o, r in zip(opacities.flatten(), ratios)]
    new_o = torch.tensor([p[0] for p in pairs]).to(opacities).reshape(opacities.shape)
    return new_o, scales * torch.tensor([p[1] for p in pairs]).to(scales)[:, None]


def run_gsplat(gsplat_ops, mcmc, params, moments, step):
    splats = torch.nn.ParameterDict({k: torch.nn.Parameter(v.clone()) for k, v in params.items()})
    opts = {k: torch.optim.Adam([p], lr=LR, eps=1e-15) for k, p in splats.items()}
    for k, p in splats.items():
        with_moments(opts[k], p, moments[k])
    strategy = mcmc.MCMCStrategy(cap_max=CAP, refine_start_iter=0, refine_stop_iter=100, refine_every=2)
    state = strategy.initialize_state()
    torch.manual_seed(step)
    strategy.step_post_backward(splats, opts, state, step, info={}, lr=LR)
    return {k: p.detach() for k, p in splats.items()}, {k: opts[k].state[p] for k, p in splats.items()}


@pytest.fixture
def gsplat_mcmc(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "torch_extensions"))  # no JIT into home
    ops = pytest.importorskip("gsplat.strategy.ops")
    torch_impl = pytest.importorskip("gsplat.cuda._torch_impl")
    monkeypatch.setattr(ops, "compute_relocation", paper_relocation)
    monkeypatch.setattr(ops, "quat_scale_to_covar_preci", torch_impl._quat_scale_to_covar_preci)
    return ops, pytest.importorskip("gsplat.strategy.mcmc")


def test_mcmc_relocates_grows_and_perturbs_as_gsplat_mcmc_strategy(gsplat_mcmc, monkeypatch):
    params, moments = inputs()
    ours, our_state, (relocation_draw, growth_draw) = run_ours(params, moments, 2, monkeypatch)
    theirs, their_state = run_gsplat(*gsplat_mcmc, params, moments, step=2)

    # Same count: the dead stay in the set, moved; growth min(cap, int(1.05·200)) − 200 = 5.
    assert len(ours["means"]) == len(theirs["means"]) == CAP
    assert len(relocation_draw) == len(DEAD) and len(growth_draw) == CAP - N
    for key in params:
        assert torch.allclose(ours[key], theirs[key], atol=1e-5, rtol=1e-5), key
    # Every dead row moved onto a live source: its SH colour is its source's.
    alive = torch.ones(N, dtype=torch.bool)
    alive[DEAD] = False
    sources = torch.where(alive)[0][relocation_draw]
    assert torch.equal(ours["sh_dc"][DEAD], params["sh_dc"][sources])
    assert torch.equal(ours["sh_dc"][N:], ours["sh_dc"][growth_draw])
    assert (torch.sigmoid(ours["opacities"]) > 0.005).all()
    moved = (ours["means"][FAINT] - params["means"][FAINT]).norm(dim=-1)  # the noise, which gsplat drew alike
    assert (moved > 1e-3).all()

    # Moments: gsplat zeroes the relocation's sources and pads the newcomers with zeros;
    # here the relocated rows and the growth's sources are zeroed as well.
    ours_only = torch.zeros(CAP, dtype=torch.bool)
    ours_only[DEAD] = True
    ours_only[growth_draw] = True
    ours_only[sources] = False
    assert ours_only.sum() >= len(DEAD)
    for key in params:
        for m in ("exp_avg", "exp_avg_sq"):
            a, b = our_state[key][m], their_state[key][m]
            assert torch.equal(a[~ours_only], b[~ours_only]), (key, m)
            assert (a[ours_only] == 0).all() and (b[ours_only] != 0).all(), (key, m)
            assert (b[sources] == 0).all() and (b[N:] == 0).all(), (key, m)
