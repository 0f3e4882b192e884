"""Every densifier keeps parameters, attributes and Adam state aligned; survivors keep their
order and state, newcomers follow them with fresh moments; binding_aware keeps faces."""

import dataclasses
from types import SimpleNamespace

import pytest
import torch

from avatarkit.densifiers import DENSIFIERS, Schedule, StepContext
from avatarkit.gaussians import GaussianSet

N, FACES = 64, 16


#: The densifiers that edit the set only by appending and removing. mcmc also rewrites rows in
#: place (relocation) and moves means every step (noise); test_mcmc.py tests its bookkeeping.
APPENDING = [name for name in DENSIFIERS.names() if name != "mcmc"]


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
    attrs = {"binding": torch.arange(N) % FACES, "uid": torch.arange(N)}
    gs = GaussianSet(params, attrs)
    opt = gs.make_optimizer({k: 1e-2 for k in params})
    sum((p.square() + p).sum() for p in gs.params.values()).backward()
    opt.step()
    return gs, opt


def stand_in_deformer(gs, seed=0):
    """A canonical body near the initial Gaussians, with region labels, anchored by face."""
    g = torch.Generator().manual_seed(seed)
    vertices = gs["means"].detach() + 0.01 * torch.randn(N, 3, generator=g)  # [V=N, 3]
    regions = torch.randint(0, 8, (N,), generator=g)  # [V]
    return SimpleNamespace(body=SimpleNamespace(vertex_regions=regions), canonical_vertices=lambda: vertices,
                           anchors=lambda s: s["binding"], attributes=lambda s: s.tensors())  # fmt: skip


def context(gs, step, seed=0, deformer=None):
    g = torch.Generator().manual_seed(seed)
    means2d = torch.rand(1, len(gs), 2, generator=g) * 80 - 8  # some off the 64² image
    means2d.requires_grad_(True)
    means2d.grad = torch.randn(1, len(gs), 2, generator=g) * 1e-3
    radii = torch.randint(0, 30, (1, len(gs), 2), generator=g, dtype=torch.int32)
    world = gs["scales"].detach().exp()
    error = torch.rand(64, 64, generator=g)
    schedule = Schedule(densify_from=1, densify_until=100, densify_every=2, opacity_reset_every=4, prune_big_after=0)
    return StepContext(step=step, gaussians=gs, means2d=means2d, radii=radii, world_scales_of=lambda: world,
                       width=64, height=64, extent=1.0, schedule=schedule, deformer=deformer,
                       error=error)  # fmt: skip


def build(name):
    cls = DENSIFIERS.get(name)
    fields = {f.name: f.default for f in dataclasses.fields(cls.Config)}
    cfg = {"name": name, "prune_opacity": 0.2} if "prune_opacity" in fields else {"name": name}
    return DENSIFIERS.build(cfg)


def moments(gs, opt):
    return {k: opt.state[p]["exp_avg"].clone() for k, p in gs.params.items()}


@pytest.mark.parametrize("with_body", [False, True], ids=["no-body", "body"])
@pytest.mark.parametrize("name", DENSIFIERS.names())
def test_parameters_and_optimizer_state_stay_aligned(name, with_body):
    gs, opt = make_set()
    deformer = stand_in_deformer(gs) if with_body else None
    densifier = build(name)
    for step in range(1, 9):
        densifier.step_post_backward(context(gs, step, seed=step, deformer=deformer))
        n = len(gs)
        for key, p in gs.params.items():
            assert p.shape[0] == n, key
            group = next(g for g in opt.param_groups if g["name"] == key)
            assert group["params"][0] is p, key
            state = opt.state.get(p)
            if state:
                assert state["exp_avg"].shape == p.shape and state["exp_avg_sq"].shape == p.shape, key
        assert gs["binding"].shape[0] == n and gs["uid"].shape[0] == n
        # A step of the optimiser on the edited set works.
        sum(p.sum() for p in gs.params.values()).backward()
        opt.step()
        opt.zero_grad()
    assert len(gs) != N  # something happened


@pytest.mark.parametrize("name", APPENDING)
def test_survivors_keep_order_and_state_newcomers_copy_a_parent_and_start_fresh(name):
    gs, opt = make_set()
    deformer = stand_in_deformer(gs)
    densifier = build(name)
    grew = shrank = False
    for step in range(1, 9):
        gs.attrs["uid"] = torch.arange(len(gs))  # a fresh identity for every row
        before, state = gs.tensors(), moments(gs, opt)
        densifier.step_post_backward(context(gs, step, seed=step, deformer=deformer))
        after, now = gs.tensors(), moments(gs, opt)
        # Survivors (non-zero position moments) come first; newcomers (zero moments) follow.
        fresh = (now["means"] == 0).all(-1)  # [N']
        k = int((~fresh).sum())
        assert not fresh[:k].any() and fresh[k:].all()
        kept = after["uid"][:k]
        assert (kept[1:] > kept[:-1]).all()  # the original order
        for key in ("means", "quats", "scales", "sh_dc", "sh_rest", "binding"):
            assert torch.equal(after[key][:k], before[key][kept]), key
        for key in ("means", "quats", "scales", "sh_dc", "sh_rest"):
            assert torch.equal(now[key][:k], state[key][kept]), key
            assert (now[key][k:] == 0).all(), key
        # Every newcomer carries the uid of an original, and its rotation and face.
        parent = after["uid"][k:]
        assert torch.equal(after["quats"][k:], before["quats"][parent])
        assert torch.equal(after["binding"][k:], before["binding"][parent])
        grew |= len(gs) > k
        shrank |= k < len(before["uid"])
        sum((p.square() + p).sum() for p in gs.params.values()).backward()
        opt.step()
        opt.zero_grad()
    assert grew and shrank


@pytest.mark.parametrize("name", APPENDING)
def test_off_schedule_steps_change_nothing(name):
    gs, opt = make_set()
    before, state = gs.tensors(), moments(gs, opt)
    densifier = build(name)
    for step in (1, 3, 5):  # densify every 2, reset every 4
        densifier.step_post_backward(context(gs, step, seed=step, deformer=stand_in_deformer(gs)))
    assert all(torch.equal(v, before[k]) for k, v in gs.tensors().items())
    assert all(torch.equal(v, state[k]) for k, v in moments(gs, opt).items())


@pytest.mark.parametrize("name", APPENDING)
def test_saved_statistics_resume_the_same_densification(name):
    runs = []
    for resume in (False, True):
        gs, _ = make_set()
        deformer = stand_in_deformer(gs)
        densifier = build(name)
        densifier.step_post_backward(context(gs, 1, seed=1, deformer=deformer))
        if resume:
            saved = {k: None if v is None else v.clone() for k, v in densifier.state_dict().items()}
            densifier = build(name)
            densifier.load_state_dict(saved)
        torch.manual_seed(0)
        densifier.step_post_backward(context(gs, 2, seed=2, deformer=deformer))
        runs.append(gs.tensors())
    assert runs[0].keys() == runs[1].keys()
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])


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


@pytest.mark.parametrize("name", APPENDING)
def test_world_scales_are_computed_only_on_steps_that_densify_or_prune(name):
    """A posed covariance's scales cost an eigendecomposition per Gaussian: a step that
    neither grows nor prunes does not ask for them, and one that does asks at most once."""
    gs, _ = make_set()
    densifier, deformer, calls = build(name), stand_in_deformer(gs), []
    for step in range(1, 9):
        ctx = context(gs, step, seed=step, deformer=deformer)
        world = ctx.world_scales_of
        ctx.world_scales_of = lambda world=world: calls.append(step) or world()
        densifier.step_post_backward(ctx)
        acts = ctx.schedule.densifies(step) or ctx.schedule.prunes(step)
        assert calls.count(step) <= (1 if acts else 0)  # a prune by opacity alone needs none
    assert calls  # growth needs them
