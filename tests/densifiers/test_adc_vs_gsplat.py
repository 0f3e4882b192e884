"""``adc`` against gsplat's ``DefaultStrategy`` (CPU) on identical inputs: two steps of
statistics, then one grow + prune.

Settings are matched where the two differ (see the ``adc`` module docstring): one camera
(gsplat multiplies pixel gradients by the camera count), world scales equal to the stored
``exp(scales)`` (gsplat's size rules read those), no screen-size pruning (off in gsplat by
default), world-size pruning from step 2 (gsplat: after ``reset_every``), no gradient
exactly at the threshold (gsplat ``>``, adc ``>=``), and no hot Gaussian over 1.6× the
world-size limit (gsplat also prunes a split child still over it; adc judges size before
splitting). gsplat 1.5.3 never resets opacity (its test ``step % reset_every == 0 & step > 0``
is always false), so adc runs without reset here.

Both lay split children out child-major and draw their offsets with one ``randn`` of the
same shape, so under the same seed even the split positions agree; the clone and prune
parts are deterministic.
"""

import math

import pytest
import torch

from avatarkit.densifiers import Schedule, StepContext
from avatarkit.gaussians import GaussianSet
from densify_fixtures import build

N, EXTENT = 300, 2.0


def inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    size = EXTENT * (0.002 + 0.148 * torch.rand(N, 3, generator=g))  # up to 0.15 × extent
    size[:10] = 0.5 * EXTENT  # far too big; kept cold below
    size[10:100] = EXTENT * (0.001 + 0.008 * torch.rand(90, 3, generator=g))  # small: cloned when hot
    opacity = torch.randn(N, 1, generator=g) * 2
    opacity[10:30] = -6.0  # under 0.005: pruned, clones and children of these included
    params = {
        "means": torch.randn(N, 3, generator=g),
        "quats": torch.randn(N, 4, generator=g),
        "scales": size.log(),
        "opacities": opacity,
        "sh_dc": torch.randn(N, 1, 3, generator=g),
        "sh_rest": torch.randn(N, 3, 3, generator=g),
    }
    moments = {k: (torch.randn(v.shape, generator=g), torch.rand(v.shape, generator=g)) for k, v in params.items()}
    steps = []
    for _ in range(2):
        grad = torch.randn(1, N, 2, generator=g) * 1e-5  # NDC norms around the 2e-4 threshold
        grad[:, :10] = 0.0
        radii = torch.randint(0, 4, (1, N, 2), generator=g, dtype=torch.int32)  # some culled
        steps.append((grad, radii))
    return params, moments, steps


def with_moments(optimizer, param, moments):
    m, v = moments
    optimizer.state[param] = {"step": torch.tensor(1.0), "exp_avg": m.clone(), "exp_avg_sq": v.clone()}


def run_adc(params, moments, steps):
    gs = GaussianSet(params)
    opt = gs.make_optimizer({k: 1e-3 for k in params})
    for k, p in gs.params.items():
        with_moments(opt, p, moments[k])
    densifier = build("adc", max_screen_size=0.0, reset_opacity=0.0)
    schedule = Schedule(densify_from=1, densify_until=100, densify_every=2, opacity_reset_every=0, prune_big_after=1)
    for step, (grad, radii) in enumerate(steps, start=1):
        means2d = torch.zeros(1, N, 2, requires_grad=True)
        means2d.grad = grad.clone()
        world = gs["scales"].detach().exp()
        ctx = StepContext(step=step, gaussians=gs, means2d=means2d, radii=radii, width=64, height=48,
                          world_scales_of=lambda: world, extent=EXTENT, schedule=schedule)  # fmt: skip
        torch.manual_seed(step)
        densifier.step_post_backward(ctx)
    return {k: p.detach() for k, p in gs.params.items()}, {k: opt.state[p] for k, p in gs.params.items()}


def run_gsplat(strategy_module, params, moments, steps):
    splats = torch.nn.ParameterDict({k: torch.nn.Parameter(v.clone()) for k, v in params.items()})
    opts = {k: torch.optim.Adam([p], lr=1e-3, eps=1e-15) for k, p in splats.items()}
    for k, p in splats.items():
        with_moments(opts[k], p, moments[k])
    strategy = strategy_module.DefaultStrategy(
        prune_opa=0.005, grow_grad2d=2e-4, grow_scale3d=0.01, prune_scale3d=0.1,
        refine_start_iter=0, refine_stop_iter=100, refine_every=2, reset_every=1,
    )  # fmt: skip
    state = strategy.initialize_state(scene_scale=EXTENT)
    for step, (grad, radii) in enumerate(steps, start=1):
        means2d = torch.zeros(1, N, 2, requires_grad=True)
        means2d.grad = grad.clone()
        info = {"width": 64, "height": 48, "n_cameras": 1, "radii": radii, "gaussian_ids": None, "means2d": means2d}
        torch.manual_seed(step)
        strategy.step_post_backward(splats, opts, state, step, info)
    return {k: p.detach() for k, p in splats.items()}, {k: opts[k].state[p] for k, p in splats.items()}


@pytest.fixture
def gsplat_strategy(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "torch_extensions"))  # no JIT into home
    return pytest.importorskip("gsplat.strategy")


def test_adc_grows_and_prunes_as_gsplat_default_strategy(gsplat_strategy):
    params, moments, steps = inputs()
    ours, our_state = run_adc(params, moments, steps)
    theirs, their_state = run_gsplat(gsplat_strategy, params, moments, steps)

    # The inputs exercise every rule, with nothing exactly at a threshold.
    grads = torch.stack([(g * torch.tensor([32.0, 24.0])).norm(dim=-1)[0] * (r > 0).all(-1)[0] for g, r in steps])
    mean = grads.sum(0) / torch.stack([(r > 0).all(-1)[0] for _, r in steps]).sum(0).clamp_min(1)  # [N]
    hot = mean > 2e-4
    big = params["scales"].exp().amax(-1) > 0.01 * EXTENT
    assert ((mean - 2e-4).abs() > 1e-9).all()
    n_clone, n_split = int((hot & ~big).sum()), int((hot & big).sum())
    assert n_clone >= 5 and n_split >= 20 and int((~hot).sum()) >= 20
    transparent = torch.sigmoid(params["opacities"][:, 0]) < 0.005
    too_big = params["scales"].exp().amax(-1) > 0.1 * EXTENT
    assert (transparent & hot).any() and (too_big & ~hot).any()
    assert not (hot & (params["scales"].exp().amax(-1) > 0.16 * EXTENT)).any()

    # Same count: originals kept, clones and children, less the pruned.
    kept = ~(hot & big) & ~transparent & ~too_big
    clones = hot & ~big & ~transparent
    children = hot & big & ~transparent
    expected = int(kept.sum()) + int(clones.sum()) + 2 * int(children.sum())
    assert len(ours["means"]) == len(theirs["means"]) == expected

    # Same parameters and Adam moments, row for row: survivors, clones, then split children.
    for key in params:
        assert torch.allclose(ours[key], theirs[key], atol=1e-6), key
        for m in ("exp_avg", "exp_avg_sq"):
            assert torch.allclose(our_state[key][m], their_state[key][m], atol=0), (key, m)
    # The clone and prune part: survivors and clones are the very inputs.
    head = int(kept.sum()) + int(clones.sum())
    rows = torch.cat([torch.where(kept)[0], torch.where(clones)[0]])
    for key in params:
        assert torch.equal(ours[key][:head], params[key][rows]), key
    # Split children: parent's scale ÷ 1.6, fresh moments.
    parents = torch.where(children)[0].repeat(2)
    assert torch.allclose(ours["scales"][head:], params["scales"][parents] - math.log(1.6), atol=1e-6)
    assert (our_state["means"]["exp_avg"][head:] == 0).all()
