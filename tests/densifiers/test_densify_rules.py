"""Each densifier rule on hand-made Gaussians whose outcome is known in advance."""

import math

import numpy as np
import pytest
import torch

from avatarkit.body_models.regions import REGIONS
from avatarkit.densifiers import Schedule
from avatarkit.densifiers.ops import allot, gaussian_kl, nearest_distance, nearest_other, within_budget
from avatarkit.errors import AvatarkitError
from densify_fixtures import EVEN, HEIGHT, WIDTH, body, build, context, gaussian_set, iso

# ---------------------------------------------------------------- shared ops


def test_gaussian_kl_matches_closed_forms_and_torch_distributions():
    # Same isotropic covariance σ², offset d: KL = d² / (2σ²).
    mu0, q = torch.zeros(1, 3), torch.tensor([[1.0, 0, 0, 0]])
    s = iso(0.1)[None]
    kl = gaussian_kl(mu0, q, s, torch.tensor([[0.0, 0.2, 0.0]]), q, s)
    assert torch.allclose(kl, torch.tensor([0.2**2 / (2 * 0.1**2)]), rtol=1e-5)
    # Concentric, isotropic σ0 vs σ1: KL = ½(3σ0²/σ1² − 3 + 6 ln(σ1/σ0)).
    kl = gaussian_kl(mu0, q, iso(0.1)[None], mu0, q, iso(0.2)[None])
    assert torch.allclose(kl, torch.tensor([0.5 * (3 * 0.25 - 3 + 6 * math.log(2))]), rtol=1e-5)
    # Identical: 0.
    assert gaussian_kl(mu0, q, s, mu0, q, s).abs().item() < 1e-6
    # Arbitrary rotations, anisotropic scales: torch.distributions in float64.
    g = torch.Generator().manual_seed(0)
    n = 16
    mu = torch.randn(2, n, 3, generator=g, dtype=torch.float64)
    qs = torch.randn(2, n, 4, generator=g, dtype=torch.float64)
    ls = torch.randn(2, n, 3, generator=g, dtype=torch.float64) * 0.5 - 1
    from avatarkit.densifiers.ops import covariances

    dists = [torch.distributions.MultivariateNormal(mu[k], covariance_matrix=covariances(qs[k], ls[k])) for k in (0, 1)]
    ref = torch.distributions.kl_divergence(dists[0], dists[1])
    assert torch.allclose(gaussian_kl(mu[0], qs[0], ls[0], mu[1], qs[1], ls[1]), ref, rtol=1e-8, atol=1e-9)


def test_nearest_other_and_nearest_distance_match_brute_force():
    g = torch.Generator().manual_seed(1)
    pts = torch.randn(40, 3, generator=g)
    groups = torch.randint(0, 6, (40,), generator=g)
    groups[0] = 99  # alone in its group
    idx, dist = nearest_other(pts, groups)
    for i in range(40):
        others = [j for j in range(40) if j != i and groups[j] == groups[i]]
        if not others:
            assert idx[i] == -1 and math.isinf(dist[i])
            continue
        d = [float((pts[i] - pts[j]).norm()) for j in others]
        assert idx[i] == others[min(range(len(d)), key=d.__getitem__)]
        assert abs(dist[i] - min(d)) < 1e-5
    idx_all, _ = nearest_other(pts)
    assert all(int(idx_all[i]) != i for i in range(40))
    twins = torch.tensor([[0.0, 0, 0], [0.0, 0, 0], [0.0, 0, 0], [5.0, 0, 0]])
    idx, dist = nearest_other(twins)
    assert all(int(idx[i]) != i and int(idx[i]) < 3 for i in range(3)) and (dist[:3] == 0).all() and idx[3] < 3
    targets = torch.randn(7, 3, generator=g)
    ref = torch.stack([min((p - t).norm() for t in targets) for p in pts])
    assert torch.allclose(nearest_distance(pts, targets), ref, atol=1e-6)


def test_allot_shares_in_proportion_and_refills_from_full_bins():
    assert allot(22, [10.0, 1.0], [100, 100]) == [20, 2]
    assert allot(30, [10.0, 1.0], [5, 100]) == [5, 25]  # the first bin is full at 5
    assert allot(3, [1.0, 1.0, 1.0, 0.0], [9, 9, 9, 9]) == [1, 1, 1, 0]  # a zero score gets nothing
    assert allot(50, [1.0, 2.0], [3, 4]) == [3, 4]  # no more than the capacity
    assert sum(allot(7, [0.3, 0.3, 0.4], [9, 9, 9])) == 7


def test_within_budget_counts_a_split_as_its_net_growth():
    priority = torch.tensor([5.0, 4.0, 3.0, 2.0, 1.0])
    clone = torch.tensor([True, False, True, False, True])
    split = ~clone
    c, s = within_budget(priority, clone, split, room=4, split_cost=2)  # 1 + 2 + 1 = 4
    assert c.tolist() == [True, False, True, False, False] and s.tolist() == [False, True, False, False, False]


# ---------------------------------------------------------------- kl (GauHuman)

SMALL, BIG = 0.004, 0.05  # under / over percent_dense × extent = 0.01


def pairs(sigma, kls, spacing=1.0):
    """Pairs of equal isotropic Gaussians whose KL (either way) is each of ``kls``: for equal
    covariances KL = d²/(2σ²), so the partners sit d = σ√(2·KL) apart; pairs lie 1 m apart."""
    means = []
    for k, kl in enumerate(kls):
        d = sigma * math.sqrt(2 * kl)
        means += [[k * spacing, 0.0, 0.0], [k * spacing + d, 0.0, 0.0]]
    return torch.tensor(means)


def test_kl_gate_clones_only_pairs_unlike_their_neighbour_and_merges_near_duplicates():
    means = pairs(SMALL, [1.0, 0.2, 0.05])  # clone | neither | merge
    gs, _ = gaussian_set(means, iso(SMALL), opacity=torch.tensor([1.0, 1.0, 2.0, 2.0, 1.0, 3.0]))
    before = gs.tensors()
    build("kl", clone_sample=False).step_post_backward(context(gs))
    # 4 untouched originals, 2 clones of the first pair, 1 Gaussian in place of the last pair.
    assert len(gs) == 7
    assert torch.equal(gs["means"][:4], before["means"][:4])
    assert torch.equal(gs["means"][4:6], before["means"][:2])
    merged = {k: v[6] for k, v in gs.tensors().items()}
    assert torch.allclose(merged["means"], before["means"][4:6].mean(0))
    assert torch.allclose(merged["opacities"], torch.tensor([2.0]))  # mean of the logits 1 and 3
    assert torch.allclose(merged["sh_dc"], before["sh_dc"][4:6].mean(0))
    assert torch.allclose(merged["sh_rest"], before["sh_rest"][4:6].mean(0))
    assert torch.allclose(merged["scales"], iso(SMALL / 0.8))
    assert torch.equal(merged["quats"], before["quats"][4])


def test_kl_clones_are_drawn_from_the_parent():
    means = pairs(SMALL, [1.0])
    gs, _ = gaussian_set(means, iso(SMALL))
    torch.manual_seed(0)
    build("kl").step_post_backward(context(gs))
    offsets = gs["means"].detach()[2:] - means  # [2, 3]
    assert len(gs) == 4 and (offsets.norm(dim=-1) > 0).all() and (offsets.abs() < 6 * SMALL).all()
    assert torch.equal(gs["scales"].detach()[2:], gs["scales"].detach()[:2])


def test_kl_gate_on_splits():
    gs, _ = gaussian_set(pairs(BIG, [1.0, 0.2]), iso(BIG))
    build("kl").step_post_backward(context(gs))
    # The second pair stays; the first is replaced by four children at scale ÷ 1.6.
    assert len(gs) == 2 + 4
    assert torch.allclose(gs["scales"].detach()[2:], iso(BIG / 1.6).expand(4, 3))


def test_kl_merges_only_small_high_gradient_pairs():
    means = torch.cat([pairs(BIG, [0.05]), pairs(SMALL, [0.05]) + torch.tensor([5.0, 0, 0])])
    scales = torch.stack([iso(BIG)] * 2 + [iso(SMALL)] * 2)
    gs, _ = gaussian_set(means, scales)
    build("kl").step_post_backward(context(gs, hot=[0, 1]))  # the big pair is hot, the small one is not
    assert len(gs) == 4


def test_kl_merges_a_mutual_pair_once():
    gs, _ = gaussian_set(pairs(SMALL, [0.05, 0.05]), iso(SMALL))
    build("kl").step_post_backward(context(gs))
    assert len(gs) == 2


def test_kl_prunes_gaussians_far_from_the_body():
    vertices = torch.tensor([[0.0, 0, 0], [1.0, 0, 0]])
    means = torch.tensor([[0.03, 0, 0], [0.0, 0.07, 0], [1.0, 0.049, 0], [1.0, -0.2, 0]])
    gs, _ = gaussian_set(means, iso(SMALL))
    build("kl").step_post_backward(context(gs, hot=[], deformer=body(vertices)))
    assert torch.equal(gs["means"].detach(), means[[0, 2]])
    # Face-local Gaussians (no canonical mesh): the rule is skipped.
    gs, _ = gaussian_set(means, iso(SMALL))
    build("kl").step_post_backward(context(gs, hot=[], deformer=body(None)))
    assert len(gs) == 4


def test_kl_searches_neighbours_within_the_parent_face():
    # Two Gaussians at the same local offset but on different faces are not neighbours.
    means = torch.tensor([[0.0, 0, 0], [0.0, 0, 0], [0.001, 0, 0]])
    gs, _ = gaussian_set(means, iso(SMALL), attrs={"binding": torch.tensor([0, 1, 1])})
    build("kl", clone_sample=False).step_post_backward(context(gs, hot=[0]))
    assert len(gs) == 4  # Gaussian 0 has no neighbour (KL = inf > 0.4): cloned, not merged


# ---------------------------------------------------------------- anisotropic (HUGS)


def spaced(n):
    return torch.arange(n, dtype=torch.float32)[:, None] * torch.tensor([[1.0, 0, 0]])


def test_anisotropic_splits_only_elongated_gaussians():
    scales = torch.log(torch.tensor([
        [0.1, 0.05, 0.05],  # max = 2 × median: split
        [0.09, 0.05, 0.05],  # 1.8 ×: kept
        [0.05, 0.05, 0.05],  # isotropic: kept
        [0.08, 0.08, 0.02],  # a disc: max = median: kept
        [0.005, 0.001, 0.001],  # small: cloned whatever its shape
    ]))  # fmt: skip
    gs, _ = gaussian_set(spaced(5), scales)
    build("anisotropic").step_post_backward(context(gs))
    assert len(gs) == 4 + 1 + 2
    assert torch.equal(gs["scales"].detach()[:4], scales[1:])
    assert torch.equal(gs["scales"].detach()[4], scales[4])
    assert torch.allclose(gs["scales"].detach()[5:], (scales[0] - math.log(1.6)).expand(2, 3))
    # ADC on the same input splits all four big Gaussians.
    gs, _ = gaussian_set(spaced(5), scales)
    build("adc").step_post_backward(context(gs))
    assert len(gs) == 1 + 1 + 8


@pytest.mark.parametrize("name", ["anisotropic", "adc"])
def test_the_cap_bounds_the_count_and_keeps_the_highest_gradients(name):
    n, cap = 10, 13
    scales = torch.stack([iso(SMALL)] * 6 + [torch.log(torch.tensor([0.1, 0.05, 0.05]))] * 4)
    gs, _ = gaussian_set(spaced(n), scales)
    ctx = context(gs)
    ctx.means2d.grad = torch.linspace(1, 2, n)[None, :, None].repeat(1, 1, 2)  # Gaussian 9 the hottest
    build(name, max_gaussians=cap).step_post_backward(ctx)
    # Splits 9, 8, 7 (one net Gaussian each) fill the room of 3.
    assert len(gs) == cap
    assert torch.equal(gs["means"].detach()[:7], spaced(n)[:7])
    # And it holds over repeated steps.
    densifier = build(name, max_gaussians=cap + 5)
    for step in range(2, 12, 2):
        densifier.step_post_backward(context(gs, step=step))
        assert len(gs) <= cap + 5
    assert len(gs) == cap + 5


def test_anisotropic_resets_no_opacity_by_default():
    schedule = type(EVEN)(**{**EVEN.__dict__, "opacity_reset_every": 2})
    for name, reset in (("anisotropic", False), ("adc", True)):
        gs, _ = gaussian_set(spaced(3), iso(SMALL), opacity=3.0)
        build(name).step_post_backward(context(gs, hot=[], schedule=schedule))
        opacity = torch.sigmoid(gs["opacities"].detach())
        assert torch.allclose(opacity, torch.full((3, 1), 0.01 if reset else torch.sigmoid(torch.tensor(3.0)).item()))


# ---------------------------------------------------------------- region_error (seed essay, faces)

SKIN, EYES = REGIONS["skin"], REGIONS["eyes"]


def face(n_skin, n_eyes, error=0.5, eye_error=None, **kw):
    """One Gaussian per body vertex; skin vertices first. Eye Gaussians sit on the left half
    of the image (error ``eye_error``), skin ones on the right (error ``error``)."""
    n = n_skin + n_eyes
    regions = torch.tensor([SKIN] * n_skin + [EYES] * n_eyes)
    gs, _ = gaussian_set(spaced(n) * 0.01, iso(SMALL), attrs={"vertex": torch.arange(n)}, **kw)
    err = torch.full((64, 64), error)
    err[:, :32] = error if eye_error is None else eye_error
    xy = torch.where((regions == EYES)[:, None], torch.tensor([[10.5, 20.5]]), torch.tensor([[50.5, 20.5]]))
    return gs, regions, err, xy


def newcomers_by_region(gs, n0, regions):
    born = regions[gs["vertex"][n0:]]
    return int((born == EYES).sum()), int((born == SKIN).sum())


def test_region_error_gives_eyes_ten_times_the_skin_density():
    for n_skin, n_eyes, budget, expected in ((100, 100, 22, (20, 2)), (300, 100, 26, (20, 6))):
        gs, regions, err, xy = face(n_skin, n_eyes)
        n0 = len(gs)
        ctx = context(gs, hot=list(range(budget)), deformer=body(None, regions), error=err, means2d=xy)
        build("region_error").step_post_backward(ctx)
        eyes, skin = newcomers_by_region(gs, n0, regions)
        assert (eyes, skin) == expected
        # New Gaussians per vertex: eyes ten times the skin's.
        assert (eyes / n_eyes) / (skin / n_skin) == pytest.approx(10.0, rel=1e-6)


def test_region_error_follows_the_error_per_gaussian():
    weights = {name: 1.0 for name in REGIONS}
    gs, regions, err, xy = face(100, 100, error=0.25, eye_error=0.5)
    ctx = context(gs, hot=list(range(30)), deformer=body(None, regions), error=err, means2d=xy)
    build("region_error", region_weights=weights).step_post_backward(ctx)
    assert newcomers_by_region(gs, 200, regions) == (20, 10)


def test_region_error_densifies_the_worst_gaussians_of_a_region():
    gs, _ = gaussian_set(spaced(8) * 0.01, iso(SMALL), attrs={"vertex": torch.arange(8)})
    err = torch.zeros(64, 64)
    err[5, 7], err[5, 40] = 0.9, 0.4  # under Gaussians 2 and 6
    xy = torch.full((8, 2), 60.5)
    xy[2], xy[6] = torch.tensor([7.2, 5.9]), torch.tensor([40.0, 5.0])
    ctx = context(gs, hot=[0, 1], deformer=body(None, None), error=err, means2d=xy)
    build("region_error").step_post_backward(ctx)
    assert torch.equal(gs["vertex"][8:], torch.tensor([2, 6]))


def test_region_error_samples_the_error_under_visible_means():
    g = torch.Generator().manual_seed(3)
    n = 50
    gs, _ = gaussian_set(torch.randn(n, 3, generator=g), iso(SMALL))
    err = torch.rand(64, 64, generator=g)
    xy = torch.rand(n, 2, generator=g) * 80 - 8  # some off the image
    radii = torch.randint(0, 2, (n,), generator=g)
    densifier = build("region_error")
    for step in (1, 3):
        densifier.step_post_backward(context(gs, step=step, error=err, means2d=xy, radii=radii))
    inside = [(0 <= x < 64) and (0 <= y < 64) and r > 0 for (x, y), r in zip(xy.tolist(), radii.tolist())]
    ref = torch.tensor([float(err[int(y), int(x)]) if ok else 0.0 for (x, y), ok in zip(xy.tolist(), inside)])
    assert torch.allclose(densifier.err_sum, 2 * ref)
    assert torch.equal(densifier.err_count, 2 * torch.tensor(inside, dtype=torch.float32))


def test_region_error_keeps_the_last_gaussian_of_every_face():
    n = 12
    binding = torch.arange(n) // 3
    opacity = torch.full((n,), -10.0)
    opacity[0] = 5.0  # face 0 has an opaque Gaussian; faces 1-3 only transparent ones
    gs, _ = gaussian_set(spaced(n), iso(SMALL), opacity=opacity, attrs={"binding": binding, "vertex": torch.arange(n)})
    build("region_error").step_post_backward(context(gs, hot=[], error=torch.ones(64, 64)))
    # Face 0 loses its transparent two; faces 1-3 would be emptied, so (as GaussianAvatars
    # does) none of theirs is pruned.
    assert gs["binding"].tolist() == [0] + [1, 1, 1, 2, 2, 2, 3, 3, 3]
    # Free Gaussians (no binding) are pruned as ADC prunes them.
    opacity = torch.tensor([-10.0] * 6 + [5.0] * 6)
    gs, _ = gaussian_set(spaced(n), iso(SMALL), opacity=opacity, attrs={"vertex": torch.arange(n)})
    build("region_error").step_post_backward(context(gs, hot=[], error=torch.ones(64, 64)))
    assert len(gs) == 6


def test_region_error_without_error_selects_as_adc():
    scales = torch.stack([iso(SMALL)] * 3 + [iso(BIG)] * 3)
    counts = []
    for name in ("adc", "region_error"):
        gs, _ = gaussian_set(spaced(6), scales)
        build(name).step_post_backward(context(gs, hot=[0, 3, 4]))
        counts.append(len(gs))
    assert counts == [6 + 1 + 2, 6 + 1 + 2]


def test_region_error_refuses_unknown_regions_and_bad_weights():
    with pytest.raises(AvatarkitError, match="unknown region.*'cheeks'"):
        build("region_error", region_weights={"cheeks": 2.0})
    with pytest.raises(AvatarkitError, match="numbers >= 0"):
        build("region_error", region_weights={"eyes": -1.0})


def test_adc_clones_a_gaussian_whose_gradient_equals_the_threshold():
    """3DGS's rule is inclusive (``>=``); gsplat's ``>`` would leave this Gaussian alone."""
    grad = 1e-5
    # the statistic ADC keeps: the pixel gradient in NDC units, (W/2, H/2) per axis, in float32
    stat = float((torch.full((2,), grad) * torch.tensor([WIDTH / 2, HEIGHT / 2])).norm())
    for threshold, grown in ((stat, 2), (float(np.nextafter(np.float32(stat), np.float32(1))), 1)):
        gs, _ = gaussian_set(spaced(1), iso(SMALL))
        build("adc", grad_threshold=threshold).step_post_backward(context(gs, grad=grad))
        assert len(gs) == grown, threshold


def test_adc_prunes_world_size_only_after_prune_big_after():
    """A Gaussian over ``max_world_size`` survives a densification at exactly ``prune_big_after``
    and is pruned at the next one."""
    at = 4
    schedule = Schedule(densify_from=1, densify_until=100, densify_every=2, opacity_reset_every=0, prune_big_after=at)
    scales = torch.stack([iso(SMALL), iso(0.5)])  # 0.5 > max_world_size 0.1 × extent 1
    kept = []
    for step in (at, at + 2):
        gs, _ = gaussian_set(spaced(2), scales)
        build("adc", grad_threshold=1.0).step_post_backward(context(gs, step=step, grad=0.0, schedule=schedule))
        kept.append(len(gs))
    assert kept == [2, 1]
