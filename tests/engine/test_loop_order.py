"""The training loop's order as the official codes have it: densification between backward and
the optimiser step (3DGS-derived loops), and training frames drawn as shuffled passes."""

from __future__ import annotations

import pytest

from avatarkit.engine.trainer import Trainer
from builders import FAST, compose_run

# GaussianAvatars on the small head, densifying at step 3 and every 3 after
RUN = [*FAST, "train.iterations=6", "schedule.paper_iterations=6", "schedule.densify_from=2",
       "schedule.densify_every=3", "schedule.densify_until=6", "schedule.opacity_reset_every=0", "~schedule.floors",
       "+schedule.floors={}", "densifier.grad_threshold=1e-9"]  # fmt: skip


@pytest.mark.parametrize("before", [True, False])
def test_a_densifying_step_skips_the_gaussians_update_only_when_densifying_first(tmp_path, before):
    trainer = Trainer(compose_run([*RUN, f"train.densify_before_step={str(before).lower()}"]), tmp_path)
    for _ in range(2):
        trainer.train_step()
    g = trainer.avatar.gaussians
    n = len(g)
    counts = {k: float(trainer.optimizer.state[p]["step"]) for k, p in g.params.items()}
    deformer = {k: float(trainer.optimizer.state[p]["step"]) for k, p in trainer.avatar.deformer.named_parameters()
                if p in trainer.optimizer.state}  # fmt: skip
    trainer.train_step()  # step 3 densifies
    assert len(g) > n  # the densifier acted
    after = {k: float(trainer.optimizer.state[p]["step"]) for k, p in g.params.items()}
    # 3DGS: the rebuilt tensors have no gradient at that step's optimizer.step, so Adam skips them
    assert after == {k: c + (0 if before else 1) for k, c in counts.items()}
    for k, p in trainer.avatar.deformer.named_parameters():  # the other groups step either way
        if k in deformer:
            assert float(trainer.optimizer.state[p]["step"]) == deformer[k] + 1


def test_methods_loop_as_their_official_code():
    for method, before, order in [("gaussianavatars", True, "epochs"), ("gauhuman", True, "epochs"),
                                  ("hugs", True, "epochs"), ("gart", False, "uniform")]:  # fmt: skip
        train = compose_run([f"method={method}"])["train"]
        assert (train["densify_before_step"], train["frame_order"]) == (before, order), method


def test_epochs_visit_every_frame_once_per_pass(tmp_path):
    trainer = Trainer(compose_run([*FAST, "train.frame_order=epochs"]), tmp_path)
    n = len(trainer.frames)
    drawn = [trainer._next_frame() for _ in range(3 * n)]
    for k in range(3):
        assert sorted(drawn[k * n : (k + 1) * n]) == list(range(n))
    assert drawn[:n] != drawn[n : 2 * n]  # each pass in a new order
    uniform = Trainer(compose_run([*FAST, "train.frame_order=uniform"]), tmp_path / "u")
    draws = [uniform._next_frame() for _ in range(3 * n)]
    assert any(sorted(draws[k * n : (k + 1) * n]) != list(range(n)) for k in range(3))  # with replacement

