"""Methods and swapped parts learn: 200 steps on the small procedural body (300 for HUGS)
beat the untrained novel-view PSNR, and the parts that make them learn are seen to act.

At 32² (the 64² subject at ``train.image_scale=0.5``, evaluated at that scale) the trained
PSNR moves with the seed (frame order, GART's and HUGS's random backgrounds) by as much as
a broken part costs: frozen positions land at 28.8 dB for gauhuman where seeds 0–2 give
28.7–29.1, GART without the blended rotation at 22.4 where seeds give 21.5–23.0, and a
densifier that never densifies is within 0.03 dB. So each case checks, from its one run:

* **PSNR.** Trained > untrained + ``gain`` and, where the seeds agree well enough, trained
  ≥ ``floor``. A floor is the lowest of seeds 0, 1, 2 less a margin of the larger of 0.5 dB
  and their spread (a fourth seed may fall about as far below the lowest as the spread,
  and 0.5 dB leaves room for other platforms' float sums), rounded down to 0.1 dB. GART's
  and HUGS's seeds spread 1.5 and 2.1 dB: their floor would sit under the gain check, so
  they have none.
* **Densification.** The densifier grows the set by ``grows`` (or prunes ``prunes``
  Gaussians) at some logged step: half the fewest the seeds gave, rounded down. A
  densifier that never acts leaves the count where it started.
* **Positions.** At least 90% of the trained Gaussians sit off every initial position
  (seeds: 100% in every case). With positions frozen only split children move: 2–58% of
  the set; GART's densification replaces 99% of its set by split children, so its case
  cannot tell (``positions=False``).
* **Blended rotation** (``rotation=True``, the gauhuman cases posed by ``LBS.skin``).
  Rendering the trained avatar with the posed frames R·R(q) replaced by R(q) costs ≥ 0.1 dB
  (seeds: 0.21–0.47 dB); where the code already drops R the control changes nothing (0 dB).
  GART's small Gaussians (``small_scale``) are below a pixel here and the control improves
  it by 0.02–0.07 dB, HUGS's loses 0.04–0.19 dB, so neither is checked; ``tet_cage`` poses
  through its own deformation gradient.

Each check was seen to fail with its part broken, and the message lists every check that
failed: ``ADC.step_post_backward`` returning at once fails all eight cases (counts), ADC
never growing the six that grow; the positions' rate at 0 fails all but GART (positions,
and the floor of tet_cage, region_error and anny); the posed frames without R fail the
five ``rotation`` cases (0.000 dB).

Measured (seeds 0 / 1 / 2; densifier: fewest Gaussians added, or removed, over the seeds;
rotation: PSNR lost by the control, fewest over the seeds):

| case | untrained | trained | floor | densifier | rotation |
|---|---|---|---|---|---|
| gart | 15.1 | 22.99 / 22.24 / 21.54 | — | +5376 | −0.07 |
| hugs, 12 cameras, 300 steps | 17.2 | 20.26 / 21.51 / 19.46 | — | +2813 | 0.04 |
| gauhuman | 17.4 | 29.08 / 28.81 / 28.70 | 28.2 | −76 | 0.38 |
| gauhuman, deformer=pose_residual | 17.4 | 30.92 / 30.79 / 31.02 | 30.2 | +614 | 0.21 |
| gauhuman, deformer=tet_cage | 17.2 | 30.68 / 30.79 / 30.43 | 29.9 | +526 | — |
| gauhuman, densifier=adc | 17.4 | 29.18 / 28.92 / 28.87 | 28.3 | +484 | 0.32 |
| gauhuman, densifier=region_error | 17.4 | 29.05 / 28.89 / 28.76 | 28.2 | +467 | 0.32 |
| gauhuman, body_model=anny | 16.0 | 26.78 / 26.74 / 26.81 | 26.2 | −5548 | 0.41 |

With GauHuman's own deformer its densifier (``kl``) only prunes in this run: no Gaussian
reaches its split or clone rules (with ``pose_residual`` or ``tet_cage`` some do). HUGS's official rates (positions without the scene extent,
triplane and colours at 1e-3) are made for 15,000 steps, so it learns the slowest of the
four in a short run. GaussianAvatars and mcmc have learning tests of their own
(``test_methods.py``, ``tests/densifiers/test_mcmc_learns.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from avatarkit.avatar.run import load_run
from avatarkit.engine.trainer import Trainer
from builders import compose_run, fast
from learning_checks import logged_counts, moved_fraction, novel_view_psnr, without_blended_rotation

#: Trained Gaussians off every initial position, at least (seeds: 1.00; frozen positions: 0.02–0.58).
MOVED = 0.9
#: PSNR the trained avatar loses without the blended LBS rotation, at least (seeds: ≥ 0.21 dB;
#: half that, so that a seed may land lower; a dropped rotation gives exactly 0).
ROTATION_DB = 0.1


@dataclass(frozen=True)
class Case:
    method: str
    overrides: tuple[str, ...] = ()
    gain: float = 6.0  # dB over the untrained avatar
    floor: float | None = None  # trained novel-view PSNR, dB (module doc: how it is set)
    grows: int = 0  # the densifier adds at least this many Gaussians by some logged step
    prunes: int = 0  # ... or removes at least this many
    positions: bool = True  # the positions check applies
    rotation: bool = False  # the blended-rotation control applies

    @property
    def id(self) -> str:
        return " ".join([self.method, *self.overrides])


CASES = [
    Case("gart", gain=5.0, grows=2600, positions=False),
    Case("hugs", ("data.n_cameras=null", "train.iterations=300", "train.checkpoint_every=300"), gain=2.0, grows=1400),
    Case("gauhuman", floor=28.2, prunes=38, rotation=True),
    Case("gauhuman", ("deformer=pose_residual",), floor=30.2, grows=300, rotation=True),
    Case("gauhuman", ("deformer=tet_cage",), floor=29.9, grows=260),
    Case("gauhuman", ("densifier=adc",), floor=28.3, grows=240, rotation=True),
    Case("gauhuman", ("densifier=region_error",), floor=28.2, grows=230, rotation=True),
    Case("gauhuman", ("body_model=anny",), floor=26.2, prunes=2700, rotation=True),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_two_hundred_steps_beat_the_untrained_avatar(case, tmp_path):
    if "body_model=anny" in case.overrides:
        pytest.importorskip("anny")
    cfg = compose_run([f"method={case.method}", *fast(case.method), "train.image_scale=0.5", "train.iterations=200",
                       "train.checkpoint_every=200", *case.overrides])  # later overrides win
    trainer = Trainer(cfg, tmp_path)
    trainer.save()  # the untrained avatar, step 0
    untrained = novel_view_psnr(tmp_path)
    start = trainer.avatar.gaussians["means"].detach().clone()
    n0 = len(start)
    trainer.fit()
    run = load_run(tmp_path)
    trained = novel_view_psnr(tmp_path, run)
    failures = []  # every check's verdict, so that one run tells which parts broke
    if trained <= untrained + case.gain:
        failures.append(f"trained novel-view PSNR {trained:.2f} dB gains under {case.gain} dB over {untrained:.2f}")
    if case.floor is not None and trained < case.floor:
        failures.append(f"trained novel-view PSNR {trained:.2f} dB under the floor {case.floor} dB")
    counts = logged_counts(tmp_path)
    if case.grows and max(counts) - n0 < case.grows:
        failures.append(f"the densifier grew {n0} Gaussians to {max(counts)} at most (+{case.grows} expected)")
    if case.prunes and n0 - min(counts) < case.prunes:
        failures.append(f"the densifier pruned {n0} Gaussians to {min(counts)} at least (-{case.prunes} expected)")
    if case.positions:
        moved = moved_fraction(start, trainer.avatar.gaussians["means"])
        if moved < MOVED:
            failures.append(f"only {moved:.0%} of the Gaussians left their initial positions ({MOVED:.0%} expected)")
    if case.rotation:
        with without_blended_rotation():
            unrotated = novel_view_psnr(tmp_path, run)  # the same loaded avatar, posed by the patched skin
        if trained - unrotated < ROTATION_DB:
            failures.append(f"rendered without the blended LBS rotation the trained avatar loses {trained - unrotated:.3f} dB "
                            f"({ROTATION_DB} expected): the posed frames do not follow the bones")
    assert not failures, "; ".join(failures)
