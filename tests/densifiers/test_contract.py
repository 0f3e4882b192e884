"""Every densifier keeps parameters, attributes and Adam state aligned; binding_aware keeps faces."""

import dataclasses

import pytest
import torch

from avatarkit.densifiers import DENSIFIERS, Schedule, StepContext
from avatarkit.gaussians import GaussianSet

N, FACES = 64, 16


def make_set(seed=0):
    g = torch.Generator().manual_seed(seed)
    params = {
        "means": torch.randn(N, 3, generator=g),
        "quats": torch.randn(N, 4, generator=g),
        "scales": torch.randn(N, 3, generator=g) - 3,
        "opacities": torch.randn(N, 1, generator=g) * 3,
        "sh_dc": torch.randn(N, 1, 3, generator=g),
        "sh_rest": torch.randn(N, 3, 3, generator=g),
    }
    gs = GaussianSet(params, {"binding": torch.arange(N) % FACES})
    opt = gs.make_optimizer({k: 1e-2 for k in params})
    sum(p.square().sum() for p in gs.params.values()).backward()
    opt.step()
    return gs, opt


def context(gs, step, seed=0):
    g = torch.Generator().manual_seed(seed)
    means2d = torch.zeros(1, len(gs), 2, requires_grad=True)
    means2d.grad = torch.randn(1, len(gs), 2, generator=g) * 1e-3
    radii = torch.randint(0, 30, (1, len(gs), 2), generator=g, dtype=torch.int32)
    world = gs["scales"].detach().exp()
    schedule = Schedule(densify_from=1, densify_until=100, densify_every=2, opacity_reset_every=4, prune_big_after=0)
    return StepContext(step=step, gaussians=gs, means2d=means2d, radii=radii, world_scales=world,
                       width=64, height=64, extent=1.0, schedule=schedule)  # fmt: skip


def build(name):
    cls = DENSIFIERS.get(name)
    fields = {f.name: f.default for f in dataclasses.fields(cls.Config)}
    cfg = {"name": name, "prune_opacity": 0.2} if "prune_opacity" in fields else {"name": name}
    return DENSIFIERS.build(cfg)


@pytest.mark.parametrize("name", DENSIFIERS.names())
def test_parameters_and_optimizer_state_stay_aligned(name):
    gs, opt = make_set()
    densifier = build(name)
    for step in range(1, 9):
        densifier.step_post_backward(context(gs, step, seed=step))
        n = len(gs)
        for key, p in gs.params.items():
            assert p.shape[0] == n, key
            group = next(g for g in opt.param_groups if g["name"] == key)
            assert group["params"][0] is p, key
            state = opt.state.get(p)
            if state:
                assert state["exp_avg"].shape == p.shape and state["exp_avg_sq"].shape == p.shape, key
        assert gs["binding"].shape[0] == n
        # A step of the optimiser on the edited set works.
        sum(p.sum() for p in gs.params.values()).backward()
        opt.step()
        opt.zero_grad()
    assert len(gs) != N  # something happened


def test_binding_aware_never_removes_the_last_gaussian_of_a_face():
    gs, _ = make_set()
    with torch.no_grad():
        gs["opacities"].fill_(-10.0)  # everything below the prune threshold
    densifier = build("binding_aware")
    densifier.step_post_backward(context(gs, 2))
    assert set(gs["binding"].tolist()) == set(range(FACES))


def test_adc_prunes_transparent_gaussians():
    gs, _ = make_set()
    with torch.no_grad():
        gs["opacities"][:10] = -10.0
        gs["opacities"][10:] = 5.0
    densifier = build("adc")
    ctx = context(gs, 2)
    ctx.means2d.grad.zero_()  # no growth: only pruning acts
    ctx.radii.fill_(1)
    ctx.world_scales = torch.full((N, 3), 1e-3)  # none too large either
    densifier.step_post_backward(ctx)
    assert len(gs) == N - 10
    assert torch.sigmoid(gs["opacities"].detach()).min() > 0.2


def test_clone_and_split_follow_the_size_threshold():
    gs, _ = make_set()
    with torch.no_grad():
        gs["opacities"].fill_(5.0)
        gs["scales"][:32] = -8.0  # small: cloned
        gs["scales"][32:] = 0.0  # large (> 0.01 extent): split in two
    densifier = build("adc")
    ctx = context(gs, 2)
    ctx.means2d.grad.fill_(1.0)  # every Gaussian over the threshold
    ctx.radii.fill_(1)
    densifier.step_post_backward(ctx)
    # 32 originals + 32 clones + 2 × 32 split children.
    assert len(gs) == 32 + 32 + 64
    assert torch.allclose(gs["scales"].detach()[-64:], torch.full((64, 3), -torch.log(torch.tensor(1.6))))
