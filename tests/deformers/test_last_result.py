"""The reuse of a deformer's last decode (avatarkit/deformers/last_result.py): the same result
only for the same tensors, unchanged in place, in the same grad mode."""

from __future__ import annotations

import torch

from avatarkit.deformers.last_result import LastResult


def test_the_last_result_is_reused_only_while_its_inputs_are_unchanged():
    x, w = torch.ones(4, 3, device="cpu"), torch.ones(3, device="cpu", requires_grad=True)
    last, calls = LastResult(), []

    def compute():
        calls.append(1)
        return x @ w

    first = last.get((x, w), compute)
    assert last.get((x, w), compute) is first and len(calls) == 1
    with torch.no_grad():
        w.add_(1.0)  # an optimizer step
    assert torch.equal(last.get((x, w), compute), torch.full((4,), 6.0, device="cpu")) and len(calls) == 2
    last.get((x.clone(), w), compute)  # equal values, another tensor
    assert len(calls) == 3
    last.get((x, w), compute)
    with torch.no_grad():
        last.get((x, w), compute)  # the same tensors, another grad mode
    assert len(calls) == 5
    last.get((x,), compute)  # fewer inputs
    assert len(calls) == 6
