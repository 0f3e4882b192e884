"""The densification clocks and size rules of the method presets, against the official
conditions written out here (train.py of 3DGS/GaussianAvatars/GauHuman, HUGS's gs_trainer.py,
GART's solver.py), in avatarkit's count of steps taken."""

import pytest
import torch

from avatarkit.densifiers import DENSIFIERS, Schedule
from avatarkit.engine.schedule import PaperSchedule
from builders import compose_group, compose_run
from densify_fixtures import context, gaussian_set, iso

def preset(name, **overrides):
    """A densifier built from its composed preset (``densifier=<name>``)."""
    return DENSIFIERS.build({**compose_group("densifier", name), **overrides})


def method_schedule(method, iterations):
    cfg = compose_run([f"method={method}", f"train.iterations={iterations}"])
    return PaperSchedule(**cfg["schedule"]).scaled(iterations).densify


def test_gauhuman_densifies_strictly_after_densify_from_iter():
    s = method_schedule("gauhuman", 1200)
    # train.py: iteration < densify_until_iter and iteration > densify_from_iter and iteration % interval == 0
    official = {it for it in range(1, 1201) if it < 1000 and it > 400 and it % 100 == 0}
    assert {it for it in range(1, 1201) if s.densifies(it)} == official == {500, 600, 700, 800, 900}


def test_hugs_and_gaussianavatars_start_strictly_after_too():
    hugs = method_schedule("hugs", 15000)
    assert {it for it in range(1, 15001) if hugs.densifies(it)} == {it for it in range(1, 15000) if it > 3000 and it % 600 == 0}
    ga = method_schedule("gaussianavatars", 600000)
    assert not ga.densifies(10000) and ga.densifies(12000)


def test_gart_prunes_on_its_own_clock_and_resets_opacity_once():
    s = method_schedule("gart", 3000)
    steps = range(1, 3001)
    # solver.py: densify when step > DENSIFY_START and step < DENSIFY_END and step % DENSIFY_INTERVAL == 0,
    # prune when step > PRUNE_START and step % PRUNE_INTERVAL == 0, reset when step + 1 in RESET_OPACITY_STEPS
    assert {t for t in steps if s.densifies(t)} == {t for t in steps if 100 < t < 2500 and t % 401 == 0}
    assert {t for t in steps if s.prunes(t)} == {t for t in steps if t > 200 and t % 401 == 0}
    assert 2807 in {t for t in steps if s.prunes(t)}  # after densification has ended
    assert {t for t in steps if s.resets_opacity(t)} == {2002}


def test_a_prune_alone_removes_transparent_gaussians_without_growth():
    gs, _ = gaussian_set(torch.zeros(4, 3), iso(0.001), opacity=torch.tensor([3.0, -5.0, 3.0, -5.0]))
    densifier = preset("gart")
    schedule = Schedule(densify_from=0, densify_until=3, densify_every=2, opacity_reset_every=0, prune_big_after=0,
                        prune_from=0, prune_every=5)  # fmt: skip
    densifier.step_post_backward(context(gs, step=5, hot=[0], schedule=schedule))  # 5: prune only
    assert len(gs) == 2 and torch.all(gs["opacities"] > 0)
    assert densifier.grad_sum.shape == (2,) and densifier.grad_sum[0] > 0  # statistics follow the survivors


def test_gart_opacity_reset_caps_at_its_value():
    gs, _ = gaussian_set(torch.zeros(3, 3), iso(0.001), opacity=torch.tensor([3.0, -1.0, -4.0]))
    before = torch.sigmoid(gs["opacities"].detach()).squeeze(-1)
    schedule = Schedule(densify_from=0, densify_until=100, densify_every=1000, opacity_reset_every=0,
                        prune_big_after=0, opacity_reset_at=(7,))  # fmt: skip
    preset("gart").step_post_backward(context(gs, step=7, hot=[], schedule=schedule))
    after = torch.sigmoid(gs["opacities"].detach()).squeeze(-1)
    assert torch.allclose(after, torch.minimum(before, torch.tensor(0.05)), atol=1e-6)


@pytest.mark.parametrize("name", ["adc", "binding_aware", "gauhuman", "hugs", "gart", "region_error"])
def test_presets_never_prune_for_screen_size(name):
    """densification_postfix zeroes max_radii2D before the prune in the official codes."""
    gs, _ = gaussian_set(torch.zeros(3, 3), iso(0.001), attrs={"binding": torch.tensor([0, 1, 2])})
    preset(name).step_post_backward(context(gs, step=2, hot=[], radii=500, extent=1.0))
    assert len(gs) == 3


def test_screen_size_pruning_still_works_when_asked_for():
    gs, _ = gaussian_set(torch.zeros(3, 3), iso(0.001))
    preset("adc", max_screen_size=20.0).step_post_backward(context(gs, step=2, hot=[], radii=500))
    assert len(gs) == 0


def test_hugs_sizes_are_relative_to_densify_extent_not_the_camera():
    # Camera extent 10: 3DGS's thresholds would be 0.1 (clone/split) and 1.0 (world-size prune).
    elongated = torch.tensor([0.05, 0.01, 0.01]).log()
    gs, _ = gaussian_set(torch.zeros(2, 3), elongated)
    with torch.no_grad():
        gs.params["scales"][1] = torch.tensor([0.15, 0.03, 0.03]).log()  # over 0.1 × densify_extent
    preset("hugs").step_post_backward(context(gs, step=2, hot=[0], extent=10.0))
    # Gaussian 0 (0.05 > 0.01 × 1.0, 5x its median) splits into two; Gaussian 1 is pruned for size.
    assert len(gs) == 2 and torch.allclose(gs["scales"].detach().exp().amax(-1), torch.tensor(0.05 / 1.6))
