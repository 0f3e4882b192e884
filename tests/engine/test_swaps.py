"""Every method composes with every deformer and every densifier preset, one part swapped at
a time, and trains two steps; the combinations that cannot work say why in one line."""

from __future__ import annotations

import math
import pytest

from avatarkit.engine.trainer import Trainer
from avatarkit.errors import AvatarkitError
from builders import FAST, compose_run, fast, group_options, method_names

PRESETS = {group: group_options(group) for group in ("deformer", "densifier")}
SMALL = {"hugs": ["deformer.init_count=0", "deformer.weights.resolution=32"],
         "hugs_per_gaussian": ["deformer.init_count=0", "deformer.weights.resolution=32",
                               "deformer.weights.prefit_steps=10"],
         "trimlp": ["deformer.weights.resolution=32"],
         "gart": ["deformer.weights.resolution=16", "deformer.weights.smoothing=2"]}  # fmt: skip

#: (method, group, preset) → what the error must say.
INCOMPATIBLE = {
    **{(m, "densifier", "binding_aware"): "deformer=triangle_binding" for m in ("gart", "hugs", "gauhuman")},
    # gaussianavatars' binding_aware densifier with free Gaussians: refused at start-up
    **{("gaussianavatars", "deformer", d): "deformer=triangle_binding"
       for d in PRESETS["deformer"] if d != "triangle_binding"},
    # HUGS's triplane decodes what these densifiers edit in place (opacity resets, merges, MCMC moves)
    **{("hugs", "densifier", d): "decodes .* instead of storing" for d in ("adc", "gart", "gauhuman", "kl", "mcmc",
                                                                          "region_error")},
    **{(m, "deformer", d): "decodes .* instead of storing" for m in ("gart", "gauhuman") for d in ("hugs", "trimlp")},
}

CASES = [(m, g, p) for m in method_names() for g, presets in PRESETS.items() for p in presets]


@pytest.mark.parametrize("method,group,preset", CASES, ids=["-".join(c) for c in CASES])
def test_method_with_one_part_swapped_trains_two_steps(method, group, preset, tmp_path):
    # The method's own size overrides apply while its deformer is kept; a swapped-in
    # deformer preset brings its own sizes (shrunk here where they dominate the time).
    own = fast(method) if group == "densifier" or preset == method else FAST
    overrides = [f"method={method}", f"{group}={preset}", *own, *(SMALL.get(preset, []) if group == "deformer" else []),
                 "train.iterations=2"]  # fmt: skip
    cfg = compose_run(list(dict.fromkeys(overrides)))
    assert cfg[group]["name"] == compose_run([f"{group}={preset}", *FAST])[group]["name"]
    expected_error = INCOMPATIBLE.get((method, group, preset))
    if expected_error:
        with pytest.raises(AvatarkitError, match=expected_error):
            Trainer(cfg, tmp_path).fit()
        return
    trainer = Trainer(cfg, tmp_path)
    stats = trainer.fit()
    assert trainer.step == 2 and math.isfinite(stats["loss"])
