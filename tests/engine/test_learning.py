"""Methods and swapped parts learn: 200 steps on the small procedural body (300 for HUGS)
beat the untrained novel-view PSNR by a margin that colour alone cannot reach.

Measured at 32² (the 64² subject at ``train.image_scale=0.5``, evaluated at that scale),
untrained → trained novel-view PSNR:

| case | untrained | trained | gain |
|---|---|---|---|
| gart | 15.1 | 23.2 | +8.0 |
| gauhuman | 17.4 | 29.1 | +11.7 |
| gauhuman, deformer=pose_residual | 17.4 | 31.1 | +13.8 |
| gauhuman, deformer=tet_cage | 17.2 | 30.3 | +13.1 |
| gauhuman, densifier=adc | 17.4 | 29.1 | +11.7 |
| gauhuman, densifier=region_error | 17.4 | 29.0 | +11.6 |
| gauhuman, body_model=anny | 16.0 | 26.9 | +10.9 |
| hugs, 12 cameras, 300 steps | 17.2 | 20.3 | +3.1 |

A run in which only the colours train (every other learning rate 0, no densification)
gains +2.9 dB for gauhuman, +1.8 dB for gart and +0.6 dB for hugs, which is what a broken
deformer, densifier or body model would leave; the thresholds sit between that and the
gains. HUGS's official rates (positions without the scene extent, triplane and colours at
1e-3) are made for 15,000 steps, so it learns the slowest of the four in a short run.
GaussianAvatars and mcmc have learning tests of their own (``test_methods.py``,
``tests/densifiers/test_mcmc_learns.py``).
"""

from __future__ import annotations

import pytest

from avatarkit.avatar.run import load_run
from avatarkit.engine.trainer import Trainer
from avatarkit.eval.evaluate import evaluate
from builders import compose_run, fast

#: (method, overrides, required gain in dB)
CASES = [
    ("gart", [], 5.0),
    ("hugs", ["data.n_cameras=null", "train.iterations=300", "train.checkpoint_every=300"], 2.0),
    ("gauhuman", [], 6.0),
    ("gauhuman", ["deformer=pose_residual"], 6.0),
    ("gauhuman", ["deformer=tet_cage"], 6.0),
    ("gauhuman", ["densifier=adc"], 6.0),
    ("gauhuman", ["densifier=region_error"], 6.0),
    ("gauhuman", ["body_model=anny"], 6.0),
]


def novel_view_psnr(run_dir) -> float:
    return evaluate(load_run(run_dir), run_dir, ["val"], 0, write_images=False)["splits"]["val"]["psnr"]


@pytest.mark.parametrize("method,overrides,margin", CASES, ids=[" ".join([c[0], *c[1]]) for c in CASES])
def test_two_hundred_steps_beat_the_untrained_avatar(method, overrides, margin, tmp_path):
    if "body_model=anny" in overrides:
        pytest.importorskip("anny")
    cfg = compose_run([f"method={method}", *fast(method), "train.image_scale=0.5", "train.iterations=200",
                       "train.checkpoint_every=200", *overrides])  # later overrides win
    trainer = Trainer(cfg, tmp_path)
    trainer.save()  # the untrained avatar, step 0
    untrained = novel_view_psnr(tmp_path)
    trainer.fit()
    trained = novel_view_psnr(tmp_path)
    assert trained > untrained + margin, (untrained, trained)
