"""A short ``densifier=mcmc`` run learns the subject: 300 steps on a 64² head clear the
untrained render by a wide margin, growing toward a budget 20% over the initial count."""

from avatarkit.densifiers import DENSIFIERS
from avatarkit.engine.trainer import Trainer
from builders import compose_run
from learning_checks import moved_fraction, novel_view_psnr

#: Trained val PSNR, at least: seeds 0 / 1 / 2 give 20.93 / 20.89 / 21.05 dB; the lowest less
#: the larger of 0.5 dB and the seeds' spread (0.16 dB), rounded down (as tests/engine/test_learning.py).
#: Frozen positions give 20.05. Today the gain check (16.81 + 4.0 = 20.81 dB) is the stricter of the
#: two; it sits 0.07 dB under seed 1.
FLOOR = 20.3


def test_a_short_mcmc_run_beats_the_untrained_baseline(tmp_path):
    """Measured: 16.8 → 20.9 dB (val PSNR); two refinements (steps 100, 200) grow 7616 → 8395;
    every Gaussian leaves its initial (face-local) position, none with the positions frozen
    (relocation and growth copy positions, and the noise scales with the positions' rate)."""
    cfg = compose_run([
        "method=gaussianavatars", "densifier=mcmc", "data.variant=procedural", "data.resolution=64", "data.n_frames=4",
        "train.iterations=300", "train.preview_every=0", "train.log_every=50",
    ])  # fmt: skip
    trainer = Trainer(cfg, tmp_path)
    n0 = len(trainer.avatar.gaussians)
    cap = int(1.2 * n0)
    trainer.densifier = DENSIFIERS.build({**cfg["densifier"], "cap_max": cap})
    trainer.save()  # the untrained avatar, step 0
    untrained = novel_view_psnr(tmp_path)
    start = trainer.avatar.gaussians["means"].detach().clone()
    trainer.fit()
    trained = novel_view_psnr(tmp_path)
    moved = moved_fraction(start, trainer.avatar.gaussians["means"])
    failures = [message for failed, message in [
        (trained <= untrained + 4.0, f"trained val PSNR {trained:.2f} dB gains under 4 dB over {untrained:.2f}"),
        (trained < FLOOR, f"trained val PSNR {trained:.2f} dB under the floor {FLOOR} dB"),
        (not n0 < len(trainer.avatar.gaussians) <= cap, f"{n0} Gaussians became {len(trainer.avatar.gaussians)} (cap {cap})"),
        (moved < 0.9, f"only {moved:.0%} of the Gaussians left their initial positions (90% expected)"),
    ] if failed]  # fmt: skip
    assert not failures, "; ".join(failures)
