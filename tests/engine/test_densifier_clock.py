"""The trainer's densifier clock: a short real training records at which trainer steps the
densifier densified, pruned and reset opacities, and compares them with the steps the
official training loops give, written out here from their sources.

3DGS's ``train.py`` (which GaussianAvatars, GauHuman and HUGS keep): the iteration counter
starts at 1 and the checks follow that iteration's backward pass::

    for iteration in range(1, iterations + 1):
        ...backward...
        if iteration < densify_until_iter:
            if iteration > densify_from_iter and iteration % densification_interval == 0:
                densify_and_prune(...)
            if iteration % opacity_reset_interval == 0:   # (or == densify_from_iter on white
                reset_opacity()                            #  backgrounds: not kept, docs/methods.md)

avatarkit hands its densifier the number of steps taken (``StepContext.step``, 1-based), which
is 3DGS's ``iteration``; the schedule object alone is tested in test_recipe_rules.py, this file
tests that the trainer feeds it the right number.

The steps are counted here by the test's own loop over ``Trainer.train_step``, never read from
the trainer, so a clock shifted inside the trainer (``step=self.step + 1``, or the increment
moved after the densifier call) moves every recorded event off the official steps.
"""

from __future__ import annotations

import pytest

from avatarkit.engine.trainer import Trainer
from builders import compose_run, fast


def official_3dgs_events(iterations, densify_from, densify_until, densify_every, opacity_reset_every):
    """3DGS train.py's densification and opacity-reset iterations (1-based), transcribed."""
    densify, reset = [], []
    for iteration in range(1, iterations + 1):
        if iteration < densify_until:
            if iteration > densify_from and iteration % densify_every == 0:
                densify.append(iteration)
            if opacity_reset_every and iteration % opacity_reset_every == 0:
                reset.append(iteration)
    return densify, reset


def train_and_record(cfg, run_dir, steps):
    """Trains ``steps`` steps and returns, by the test's own step count, the steps at which the
    densifier grew, pruned and reset opacities."""
    trainer = Trainer(cfg, run_dir)
    events = {"grow": [], "prune": [], "reset": []}
    now = [0]
    densifier, gaussians = trainer.densifier, trainer.avatar.gaussians
    densify_and_prune, reset = densifier._densify_and_prune, gaussians.reset

    def recording_densify_and_prune(ctx, grow, prune):
        if grow:
            events["grow"].append(now[0])
        if prune:
            events["prune"].append(now[0])
        return densify_and_prune(ctx, grow, prune)

    def recording_reset(name, value):
        if name == "opacities":
            events["reset"].append(now[0])
        return reset(name, value)

    densifier._densify_and_prune = recording_densify_and_prune
    gaussians.reset = recording_reset
    for step in range(1, steps + 1):
        now[0] = step
        trainer.train_step()
    assert trainer.step == steps
    assert trainer.avatar.gaussians is gaussians  # the recorder saw the set that trained
    return events


# Paper numbers chosen so that run steps equal paper steps (paper_iterations = iterations) and
# both boundaries fall on a multiple of the interval: densify_from (8) is excluded (strictly
# after), densify_until (24) is excluded, and so is the reset at 24.
ITERATIONS = 26
ADC_SCHEDULE = dict(densify_from=8, densify_until=24, densify_every=4, opacity_reset_every=6)


def test_adc_densifies_and_resets_opacity_at_3dgs_iterations(tmp_path):
    # gaussianavatars: the binding-aware ADC, whose clock is ADC's step_post_backward
    s = ADC_SCHEDULE
    cfg = compose_run(["method=gaussianavatars", *fast("gaussianavatars"), f"train.iterations={ITERATIONS}",
                       f"schedule.paper_iterations={ITERATIONS}", *(f"schedule.{k}={v}" for k, v in s.items()),
                       "schedule.floors.densify_every=1", "schedule.floors.opacity_reset_every=1",
                       "schedule.floors.sh_up_every=1"])  # fmt: skip
    assert cfg["densifier"]["reset_opacity"] > 0
    events = train_and_record(cfg, tmp_path, ITERATIONS)
    densify, reset = official_3dgs_events(ITERATIONS, **s)
    assert (densify, reset) == ([12, 16, 20], [6, 12, 18])  # the transcription, spelled out
    # 3DGS prunes inside densify_and_prune: the same iterations
    assert events == {"grow": densify, "prune": densify, "reset": reset}


def official_gart_events(total_steps, densify_start, densify_end, densify_interval, prune_start, prune_interval,
                         reset_opacity_steps):  # fmt: skip
    """GART solver.py ``run``'s densify, prune and opacity-reset steps, transcribed, returned
    as the number of optimisation steps taken when each happens. Its loop variable is 0-based
    (``for step in range(TOTAL_steps)``, checks after ``optimizer.step()``), so at loop index
    ``step`` the steps taken are ``step + 1``; the reset tests ``step + 1`` itself."""
    densify, prune, reset = [], [], []
    for step in range(total_steps):
        taken = step + 1
        if step > densify_start and step < densify_end and step % densify_interval == 0:
            densify.append(taken)
        if step > prune_start and step % prune_interval == 0:
            prune.append(taken)
        if (step + 1) in reset_opacity_steps:
            reset.append(taken)
    return densify, prune, reset


GART_SCHEDULE = dict(densify_from=3, densify_until=20, densify_every=5, prune_from=4, prune_every=7)
GART_RESET_AT = 13


@pytest.fixture(scope="module")
def gart_events(tmp_path_factory):
    s = GART_SCHEDULE
    cfg = compose_run(["method=gart", *fast("gart"), f"train.iterations={ITERATIONS}",
                       f"schedule.paper_iterations={ITERATIONS}", *(f"schedule.{k}={v}" for k, v in s.items()),
                       "schedule.opacity_reset_every=0", f"schedule.opacity_reset_at=[{GART_RESET_AT}]"])  # fmt: skip
    assert cfg["densifier"]["reset_opacity"] > 0
    return train_and_record(cfg, tmp_path_factory.mktemp("gart"), ITERATIONS)


def test_gart_prune_clock_and_densify_clock_at_3dgs_style_iterations(gart_events):
    """GART's own pruning clock, read as avatarkit documents it (densifiers/base.py Schedule:
    densify when densify_from < step < densify_until, step % densify_every == 0; prune alone
    when prune_from < step, step % prune_every == 0, no end; reset after exactly the listed
    steps), with step the 1-based iteration of 3DGS's loop."""
    s = GART_SCHEDULE
    densify = [i for i in range(1, ITERATIONS + 1)
               if s["densify_from"] < i < s["densify_until"] and i % s["densify_every"] == 0]  # fmt: skip
    prune = [i for i in range(1, ITERATIONS + 1) if i > s["prune_from"] and i % s["prune_every"] == 0]
    assert (densify, prune) == ([5, 10, 15], [7, 14, 21])  # 21: after densification ended
    assert gart_events == {"grow": densify, "prune": prune, "reset": [GART_RESET_AT]}


def test_gart_solver_loop_fires_the_same_numbered_events_one_step_later(gart_events):
    """docs/methods.md ("Training loop, common to all"): an official loop that counts from 0
    fires the same numbered event one optimiser step later; GART's opacity reset, tested on
    ``step + 1``, falls on the same step."""
    s = GART_SCHEDULE
    densify, prune, reset = official_gart_events(ITERATIONS, s["densify_from"], s["densify_until"], s["densify_every"],
                                                 s["prune_from"], s["prune_every"], [GART_RESET_AT])  # fmt: skip
    assert gart_events["grow"] == [taken - 1 for taken in densify]
    assert gart_events["prune"] == [taken - 1 for taken in prune]
    assert gart_events["reset"] == reset == [GART_RESET_AT]
