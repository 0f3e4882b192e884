"""A short ``densifier=mcmc`` run learns the subject: 300 steps on a 64² head clear the
untrained render by a wide margin, growing toward a budget 20% over the initial count."""

from avatarkit.densifiers import DENSIFIERS
from avatarkit.avatar.run import load_run
from avatarkit.engine.trainer import Trainer
from avatarkit.eval.evaluate import evaluate
from builders import compose_run


def test_a_short_mcmc_run_beats_the_untrained_baseline(tmp_path):
    """Measured: 16.7 → 21.8 dB (val PSNR); two refinements (steps 100, 200) grow 7616 → 8395."""
    cfg = compose_run([
        "method=gaussianavatars", "densifier=mcmc", "data.variant=procedural", "data.resolution=64", "data.n_frames=4",
        "train.iterations=300", "train.preview_every=0", "train.log_every=50",
    ])  # fmt: skip
    trainer = Trainer(cfg, tmp_path)
    n0 = len(trainer.avatar.gaussians)
    cap = int(1.2 * n0)
    trainer.densifier = DENSIFIERS.build({**cfg["densifier"], "cap_max": cap})
    trainer.save()  # the untrained avatar, step 0
    untrained = evaluate(load_run(tmp_path), tmp_path, ["val"], 0, write_images=False)["splits"]["val"]["psnr"]
    trainer.fit()
    trained = evaluate(load_run(tmp_path), tmp_path, ["val"], 0, write_images=False)["splits"]["val"]["psnr"]
    assert trained > untrained + 4.0, (untrained, trained)
    assert n0 < len(trainer.avatar.gaussians) <= cap
