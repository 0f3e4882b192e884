"""``mcmc``: Eq. 9 of 3DGS-MCMC against a transcription of the paper, relocation, growth
and noise bookkeeping, the cap, the loss terms, and the settings it refuses."""

import math

import pytest
import torch

from avatarkit.densifiers import Schedule, StepContext
from avatarkit.densifiers.ops import binomials, covariances, relocated
from avatarkit.errors import AvatarkitError
from avatarkit.gaussians import GaussianSet
from densify_fixtures import build, prime_adam

EVERY_2 = Schedule(densify_from=1, densify_until=1000, densify_every=2, opacity_reset_every=0, prune_big_after=0)
LR = 1e-3


def eq9(o: float, n: int, min_opacity: float) -> tuple[float, float]:
    """3DGS-MCMC Eq. 9, term by term in float64: N copies of opacity o' = 1 − (1 − o)^(1/N)
    and scale factor o / Σ_{i=1..N} Σ_{k=0..i−1} C(i−1, k)·(−1)^k/√(k+1)·o'^(k+1); o' clamped
    to [min_opacity, 1 − ε32] first, as gsplat 1.6's kernel does."""
    new = 1.0 - (1.0 - o) ** (1.0 / n)
    new = min(max(new, min_opacity), 1.0 - 2.0**-23)
    denom = sum(math.comb(i - 1, k) * (-1.0) ** k / math.sqrt(k + 1) * new ** (k + 1)
                for i in range(1, n + 1) for k in range(i))  # fmt: skip
    return new, o / denom


def test_relocation_matches_the_papers_formula():
    g = torch.Generator().manual_seed(0)
    o = torch.rand(200, generator=g, dtype=torch.float64) * 0.99 + 0.005
    o = torch.cat([o, torch.tensor([0.01, 0.9999], dtype=torch.float64)])
    n = torch.cat([torch.randint(1, 60, (200,), generator=g), torch.tensor([5, 51])])  # above 51: clamped to 51
    scales = torch.rand(len(o), 3, generator=g, dtype=torch.float64) + 0.1
    new_o, new_s = relocated(o, scales, n, binomials(51), 0.005)
    for j in range(len(o)):
        ref_o, factor = eq9(float(o[j]), min(int(n[j]), 51), 0.005)
        assert float(new_o[j]) == pytest.approx(ref_o, rel=1e-10)
        assert torch.allclose(new_s[j], scales[j] * factor, rtol=1e-8)
    assert float(new_o[-2]) == 0.005  # 1 − 0.99^(1/5) ≈ 0.002: the floor applies before the scale
    # Unclamped, N copies composite to the source's opacity; one copy is the source.
    free = (new_o > 0.005) & (n <= 51)
    assert torch.allclose(1 - (1 - new_o[free]) ** n[free], o[free], rtol=1e-10)
    assert torch.allclose(new_s[n == 1], scales[n == 1]) and torch.allclose(new_o[n == 1], o[n == 1])
    # float32 inputs come back in float32, within float32 precision of the reference.
    o32, s32 = relocated(o.float(), scales.float(), n, binomials(51), 0.005)
    assert o32.dtype == s32.dtype == torch.float32
    assert torch.allclose(s32.double(), new_s, rtol=1e-5)


def gaussian_set(n=40, seed=0, dead=(), adam=True):
    g = torch.Generator().manual_seed(seed)
    params = {
        "means": torch.randn(n, 3, generator=g),
        "quats": torch.randn(n, 4, generator=g),
        "scales": torch.randn(n, 3, generator=g) * 0.3 - 3,
        "opacities": torch.randn(n, 1, generator=g),  # opacities 0.1–0.9: Eq. 9's floor stays clear
        "sh_dc": torch.randn(n, 1, 3, generator=g),
        "sh_rest": torch.randn(n, 3, 3, generator=g),
    }
    params["opacities"][list(dead)] = -8.0  # opacity 3e-4: dead
    gs = GaussianSet(params, {"binding": torch.arange(n) % 7, "uid": torch.arange(n)})
    opt = gs.make_optimizer({k: LR for k in params})
    if adam:
        prime_adam(gs, opt, params)
    return gs, opt


def context(gs, step):
    means2d, world = torch.zeros(1, len(gs), 2, requires_grad=True), gs["scales"].detach().exp()
    return StepContext(step=step, gaussians=gs, means2d=means2d, radii=torch.ones(1, len(gs), 2, dtype=torch.int32),
                       world_scales_of=lambda: world, width=64, height=64, extent=1.0,
                       schedule=EVERY_2)  # fmt: skip


def snapshot(gs):
    """Copies of every per-Gaussian tensor (``tensors()`` shares storage with the parameters)."""
    return {k: v.clone() for k, v in gs.tensors().items()}


def moments(gs, opt):
    return {k: {m: opt.state[p][m].clone() for m in ("exp_avg", "exp_avg_sq")} for k, p in gs.params.items()}


def test_relocation_copies_a_live_source_with_every_attribute_and_fresh_moments():
    dead = [3, 8, 9, 20, 31]
    gs, opt = gaussian_set(dead=dead)
    before, state = snapshot(gs), moments(gs, opt)
    torch.manual_seed(0)
    rows, sources = build("mcmc").relocate(gs)
    after, now = gs.tensors(), moments(gs, opt)
    assert rows.tolist() == dead and len(gs) == 40
    source = after["uid"][dead]  # the uid travels with the copy
    assert torch.equal(source, sources)
    assert not torch.isin(source, torch.tensor(dead)).any()
    counts = torch.bincount(source, minlength=40)
    touched = torch.zeros(40, dtype=torch.bool)
    touched[dead] = touched[source] = True
    for key in before:
        assert torch.equal(after[key][dead], after[key][source]), key  # exact copies of the updated source
        assert torch.equal(after[key][~touched], before[key][~touched]), key  # nobody else changes
    for key in ("means", "quats", "sh_dc", "sh_rest", "binding"):
        assert torch.equal(after[key][source], before[key][source]), key
    # The source and its copies share Eq. 9's opacity and extent.
    for s in source.unique():
        o = torch.sigmoid(before["opacities"][s]).item()
        ref_o, factor = eq9(o, int(counts[s]) + 1, 0.005)
        assert torch.sigmoid(after["opacities"][s]).item() == pytest.approx(ref_o, rel=1e-5)
        assert torch.allclose(after["scales"][s], before["scales"][s] + math.log(factor), atol=1e-5)
    for key in state:
        for m in ("exp_avg", "exp_avg_sq"):
            assert (now[key][m][touched] == 0).all(), (key, m)
            assert torch.equal(now[key][m][~touched], state[key][m][~touched]), (key, m)


def test_growth_appends_copies_drawn_by_opacity_up_to_the_cap():
    gs, opt = gaussian_set(n=64)
    densifier = build("mcmc", cap_max=100, noise_lr=0.0)
    sizes = []
    for step in range(1, 41):
        before = snapshot(gs)
        torch.manual_seed(step)
        densifier.step_post_backward(context(gs, step))
        sizes.append(len(gs))
        grown = len(gs) - len(before["uid"])
        if step % 2:
            assert grown == 0
            continue
        assert grown == min(100, int(1.05 * len(before["uid"]))) - len(before["uid"])
        if grown:
            kids = gs.tensors()
            parent = kids["uid"][-grown:]
            for key in ("means", "quats", "sh_dc", "binding", "opacities", "scales"):
                assert torch.equal(kids[key][-grown:], kids[key][parent]), key
            for key, p in gs.params.items():
                state = opt.state[p]
                assert (state["exp_avg"][-grown:] == 0).all() and (state["exp_avg"][parent] == 0).all(), key
        gs.attrs["uid"] = torch.arange(len(gs))
    assert max(sizes) == sizes[-1] == 100
    assert sizes[:4] == [64, 67, 67, 70]  # int(1.05·64) = 67, int(1.05·67) = 70


def test_draws_follow_opacity():
    """Sources are drawn ∝ opacity: a Gaussian 9× as opaque is drawn about 9× as often."""
    gs, _ = gaussian_set(n=2, adam=False)
    with torch.no_grad():
        gs.params["opacities"].copy_(torch.logit(torch.tensor([[0.9], [0.1]])))
    densifier = build("mcmc", cap_max=4000, growth=1000.0)
    torch.manual_seed(0)
    densifier.grow(gs)
    share = (gs["uid"][2:] == 0).float().mean().item()
    assert share == pytest.approx(0.9, abs=0.02)


def test_the_count_never_exceeds_the_cap_and_a_set_over_it_is_refused():
    gs, _ = gaussian_set(n=64, dead=range(0, 64, 3))
    densifier = build("mcmc", cap_max=70)
    for step in range(1, 21):
        densifier.step_post_backward(context(gs, step))
        assert len(gs) <= 70
    assert len(gs) == 70
    with pytest.raises(AvatarkitError, match="densifier.cap_max=60 is below the 70 Gaussians"):
        build("mcmc", cap_max=60).step_post_backward(context(gs, 1))


def test_noise_is_the_covariance_times_a_gated_normal_draw():
    gs, opt = gaussian_set(n=50)
    with torch.no_grad():
        gs.params["opacities"][:10] = 8.0  # opaque: the gate shuts
    before = snapshot(gs)
    densifier = build("mcmc", noise_lr=5e5)
    torch.manual_seed(3)
    densifier.step_post_backward(context(gs, 1))  # an odd step: noise only
    torch.manual_seed(3)
    z = torch.randn(50, 3)
    o = torch.sigmoid(before["opacities"].double())[:, 0]
    gate = 1 / (1 + torch.exp(-100 * ((1 - o) - 0.995)))  # 3DGS-MCMC's op_sigmoid(1 − o)
    expected = before["means"].double() + (covariances(before["quats"].double(), before["scales"].double())
                                           @ (z.double() * gate[:, None] * 5e5 * LR)[..., None])[..., 0]  # fmt: skip
    assert torch.allclose(gs["means"].double(), expected, atol=1e-6)
    assert (gs["means"][:10] - before["means"][:10]).abs().max() < 1e-9
    assert (gs["means"][10:] - before["means"][10:]).abs().max() > 1e-4
    # Stored units u world units long (a face scale): the stored step is u²·Σ·z·… (world
    # covariance u²Σ, world lr u·lr, a world step u times a stored one).
    ctx = context(gs, 1)
    ctx.world_scales = ctx.world_scales * 0.1
    start = gs["means"].detach().clone()
    torch.manual_seed(3)
    densifier.step_post_backward(ctx)
    assert torch.allclose(gs["means"] - start, 0.01 * (expected - before["means"].double()).float(), atol=1e-6)
    # The lr is the optimiser's current means lr.
    gs.set_lr("means", 0.0)
    moved = gs["means"].detach().clone()
    densifier.step_post_backward(context(gs, 3))
    assert torch.equal(gs["means"], moved)


def test_regularisers_are_gsplats_loss_terms():
    gs, _ = gaussian_set(n=30)
    terms = build("mcmc", opacity_reg=0.02, scale_reg=0.5).regularisers(gs)
    assert terms["opacity_reg"].item() == pytest.approx(0.02 * torch.sigmoid(gs["opacities"]).mean().item())
    assert terms["scale_reg"].item() == pytest.approx(0.5 * gs["scales"].exp().mean().item())
    terms["scale_reg"].backward()
    assert gs["scales"].grad is not None
    assert build("mcmc", opacity_reg=0.0, scale_reg=0.0).regularisers(gs) == {}


@pytest.mark.parametrize("key,value", [("cap_max", 0), ("cap_max", 2**24 + 1), ("cap_max", 1.5), ("n_max", 0),
                                       ("min_opacity", 0.0), ("min_opacity", 1.0), ("growth", -0.1),
                                       ("noise_lr", float("nan")), ("scale_reg", -1.0)])  # fmt: skip
def test_out_of_range_settings_are_refused_by_key(key, value):
    with pytest.raises(AvatarkitError, match=f"densifier.{key} must be"):
        build("mcmc", **{key: value})


def test_off_schedule_steps_only_add_noise_and_resume_needs_only_the_rng():
    gs, opt = gaussian_set(n=40, dead=[1, 2])
    before, state = snapshot(gs), moments(gs, opt)
    for step in (1, 3, 5):  # densify every 2
        build("mcmc", noise_lr=0.0).step_post_backward(context(gs, step))
        build("mcmc").step_post_backward(context(gs, step))  # noise moves the means, nothing else
    after = gs.tensors()
    assert all(torch.equal(after[k], before[k]) for k in before if k != "means")
    assert not torch.equal(after["means"], before["means"])
    assert moments(gs, opt).keys() == state.keys()
    assert all(torch.equal(moments(gs, opt)[k][m], state[k][m]) for k in state for m in state[k])
    # Nothing but the global RNG carries over between steps (the trainer's checkpoint saves it).
    runs = []
    for _ in range(2):
        gs, _ = gaussian_set(n=40, dead=[1, 2])
        densifier = build("mcmc")
        assert densifier.state_dict() == {}
        torch.manual_seed(5)
        densifier.step_post_backward(context(gs, 2))
        runs.append(snapshot(gs))
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])
