"""Learning-rate curves and schedule scaling against the official codes' functions, written
out here from their sources: 3DGS's ``get_expon_lr_func`` (GaussianAvatars, GauHuman and
HUGS copy it) and GART's ``get_expon_lr_func_interval`` (lib_gart/optim_utils.py)."""

from __future__ import annotations

import numpy as np
import pytest

from avatarkit.deformers.lbs import LBS
from avatarkit.engine.schedule import PaperSchedule
from avatarkit.engine.trainer import Trainer
from avatarkit.errors import AvatarkitError
from builders import compose_run, fast


def official_expon(step, lr_init, lr_final, lr_delay_steps=0, lr_delay_mult=1.0, max_steps=1000000):
    """3DGS's get_expon_lr_func(...)(step)."""
    if step < 0 or (lr_init == 0.0 and lr_final == 0.0):
        return 0.0
    if lr_delay_steps > 0:
        delay_rate = lr_delay_mult + (1 - lr_delay_mult) * np.sin(0.5 * np.pi * np.clip(step / lr_delay_steps, 0, 1))
    else:
        delay_rate = 1.0
    t = np.clip(step / max_steps, 0, 1)
    return delay_rate * np.exp(np.log(lr_init) * (1 - t) + np.log(lr_final) * t)


def official_interval(step, init_step, final_step, lr_init, lr_final, lr_delay_steps=0, lr_delay_mult=1.0):
    """GART's get_expon_lr_func_interval(...)(step)."""
    if step < init_step or step > final_step or (lr_init == 0.0 and lr_final == 0.0):
        return 0.0
    if lr_delay_steps > 0:
        delay_rate = lr_delay_mult + (1 - lr_delay_mult) * np.sin(
            0.5 * np.pi * np.clip((step - init_step) / lr_delay_steps, 0, 1))  # fmt: skip
    else:
        delay_rate = 1.0
    t = np.clip((step - init_step) / (final_step - init_step), 0, 1)
    return delay_rate * np.exp(np.log(lr_init) * (1 - t) + np.log(lr_final) * t)


def run_schedule(method, iterations):
    cfg = compose_run([f"method={method}", f"train.iterations={iterations}"])
    return PaperSchedule(**cfg["schedule"]).scaled(iterations), cfg["lr"]


@pytest.mark.parametrize("iterations", [1200, 3000])
def test_gauhuman_position_lr_decays_over_30000_steps_whatever_the_run(iterations):
    sched, lr = run_schedule("gauhuman", iterations)
    for step in [0, 1, 400, 1199, iterations - 1]:
        ours = sched.lr("means", step, lr["means"], lr["means_final"])
        # arguments/__init__.py: position_lr_delay_mult 0.01 with no delay steps, max_steps 30,000
        theirs = official_expon(step, 1.6e-4, 1.6e-6, lr_delay_mult=0.01, max_steps=30000)
        assert ours == pytest.approx(theirs, rel=1e-12), step
    end = sched.lr("means", 1200, lr["means"], lr["means_final"]) / lr["means"]
    assert end == pytest.approx(0.01 ** (1200 / 30000))  # 0.83x at GauHuman's last step


@pytest.mark.parametrize("iterations", [15000, 3000])
def test_hugs_position_lr_is_position_init_times_smpl_spatial_over_30000_steps(iterations):
    sched, lr = run_schedule("hugs", iterations)
    assert lr["means_scale_by_extent"] is False
    for step in [0, 2999, 7500, 14998]:
        ours = sched.lr("means", step, lr["means"], lr["means_final"])
        theirs = official_expon(step, 1.6e-4 * 2.0, 1.6e-6 * 2.0, lr_delay_mult=0.01, max_steps=30000)
        assert ours == pytest.approx(theirs, rel=1e-12), step


def test_gart_position_and_interval_lrs_at_the_3000_step_profile():
    sched, lr = run_schedule("gart", 3000)
    assert lr["means_scale_by_extent"] is False  # LR_P is used as it is
    extra = {**LBS.learning_rates, **lr["extra"]}  # the deformer's own rates, as the trainer reads them
    for step in [0, 1499, 1500, 1501, 2250, 2999]:
        ours = sched.lr("means", step, lr["means"], lr["means_final"])
        assert ours == pytest.approx(official_expon(step, 1.6e-4, 1.6e-6, lr_delay_mult=0.01, max_steps=3000)), step
        for group, init, final in [("weight_source.correction", 1e-4, 1e-5), ("weight_source.extra", 3e-5, 3e-6)]:
            ours = sched.lr(group, step, extra[group], lr["extra_final"][group])
            theirs = official_interval(step, 1500, 3000, init, final, lr_delay_mult=0.01)
            assert ours == pytest.approx(theirs, rel=1e-12, abs=0), (group, step)
        # The latent-bone MLP keeps LR_W_REST_BONES, stepped only once pose optimisation starts.
        assert sched.lr("latent", step, extra["latent"], extra["latent"]) == (3e-5 if step >= 1500 else 0)


def test_a_horizon_equal_to_the_run_scales_with_it():
    """GaussianAvatars decays over its 600k-step run; 3000 steps follow the same curve 200x faster."""
    sched, lr = run_schedule("gaussianavatars", 3000)
    for step in [0, 1000, 2999]:
        ours = sched.lr("means", step, lr["means"], lr["means_final"])
        assert ours == pytest.approx(official_expon(step * 200, 5e-3, 5e-5, max_steps=600000)), step


def test_trainer_sets_the_scheduled_rates_on_its_groups(tmp_path):
    trainer = Trainer(compose_run(["method=gart", *fast("gart"), "train.iterations=3000"]), tmp_path)
    for step in [0, 1500, 2999]:
        trainer.step = step
        trainer._update_lr()
        rates = {g["name"]: g["lr"] for g in trainer.optimizer.param_groups}
        assert rates["means"] == pytest.approx(official_expon(step, 1.6e-4, 1.6e-6, max_steps=3000))
        assert rates["deformer.weight_source.correction"] == pytest.approx(official_interval(step, 1500, 3000, 1e-4, 1e-5))
        assert rates["deformer.latent.net.0.weight"] == (3e-5 if step >= 1500 else 0.0)
        assert rates["sh_dc"] == 5e-3  # constant groups untouched


def test_scaled_keys_scale_and_unscaled_ones_do_not():
    paper = PaperSchedule(paper_iterations=30000, densify_from=500, densify_every=100, sh_up_every=1000,
                          opacity_reset_at=[2002], sh_up_at=[2000], lr_start={"net": 1500}, lr_end={"net": 20000},
                          unscaled={"lr_end": {"means": 30000}}, floors={"densify_every": 10})  # fmt: skip
    run = paper.scaled(3000)
    assert (run.densify.densify_from, run.densify.densify_every, run.sh_up_every) == (50, 10, 100)
    assert run.densify.opacity_reset_at == (200,) and run.sh_up_at == (200,)
    assert run.lr_start == {"net": 150} and run.lr_end == {"net": 2000, "means": 30000}


def test_scaled_steps_round_to_the_nearest_step():
    # 500 · 1000 / 30000 = 16.7 → 17 and 2002 · 0.1 = 200.2 → 200: nearest, not floored or ceiled
    paper = PaperSchedule(paper_iterations=30000, densify_from=500, opacity_reset_at=[2002], sh_up_at=[2000])
    assert paper.scaled(1000).densify.densify_from == 17
    assert PaperSchedule(paper_iterations=3000, opacity_reset_at=[2002]).scaled(300).densify.opacity_reset_at == (200,)


def test_sh_degree_rises_at_listed_steps_or_periodically():
    gart, _ = run_schedule("gart", 3000)
    assert [gart.sh_degree(s, 1) for s in (0, 1999, 2000, 2999)] == [0, 0, 1, 1]
    base = PaperSchedule().scaled(30000)
    assert [base.sh_degree(s, 3) for s in (999, 1000, 2500, 9000)] == [0, 1, 2, 3]


def test_schedule_mistakes_are_named():
    with pytest.raises(AvatarkitError, match="schedule.unscaled: unknown key"):
        PaperSchedule(unscaled={"densify_from": 10})
    with pytest.raises(AvatarkitError, match="both set"):
        PaperSchedule(lr_end={"means": 10}, unscaled={"lr_end": {"means": 20}})


def test_a_schedule_for_an_unknown_lr_group_is_refused(tmp_path):
    with pytest.raises(AvatarkitError, match=r"names learning-rate group\(s\) \['bogus'\]"):
        Trainer(compose_run(["method=gauhuman", *fast("gauhuman"), "+schedule.lr_start.bogus=5"]), tmp_path)


@pytest.mark.parametrize("profile, total, every, until, prune_from, sh_at, w_start", [
    ("people_1m", 2000, 301, 1500, 100, 1000, 500), ("people_30s", 1000, 201, 800, 100, 500, 500)])  # fmt: skip
def test_gart_shorter_profiles_follow_their_official_files(profile, total, every, until, prune_from, sh_at, w_start):
    cfg = compose_run([f"method=gart/{profile}", f"train.iterations={total}"])
    assert cfg["method_name"] == f"gart_{profile}" and cfg["densifier"]["prune_opacity"] == 0.1
    run = PaperSchedule(**cfg["schedule"]).scaled(total)
    steps = range(1, total + 1)
    s = run.densify
    assert {t for t in steps if s.densifies(t)} == {t for t in steps if 100 < t < until and t % every == 0}
    assert {t for t in steps if s.prunes(t)} == {t for t in steps if t > prune_from and t % every == 0}
    assert not any(s.resets_opacity(t) for t in steps)
    assert run.sh_up_at == (sh_at,) and run.lr_start == dict.fromkeys(["weight_source.correction", "weight_source.extra", "latent"], w_start)
