"""Fixtures of the evaluation tests: random LPIPS weights in torchvision's and lpips' layouts."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from lpips_nets import HEAD_CHANNELS, features


@pytest.fixture(scope="session")
def lpips_weights(tmp_path_factory) -> dict[str, Path]:
    """Random trunk state dicts (``features.*`` keys) and random non-negative heads, on disk."""
    root = tmp_path_factory.mktemp("lpips_weights")
    heads_dir = root / "heads"
    heads_dir.mkdir()
    out = {"heads": heads_dir}
    for i, net in enumerate(("alex", "vgg")):
        torch.manual_seed(10 + i)
        state = {f"features.{k}": v for k, v in features(net).state_dict().items()}
        state["classifier.1.weight"] = torch.zeros(2, 2)  # torchvision files carry the classifier too
        torch.save(state, root / f"{net}.pth")
        heads = {f"lin{j}.model.1.weight": torch.rand(1, c, 1, 1) for j, c in enumerate(HEAD_CHANNELS[net])}
        torch.save(heads, heads_dir / f"{net}.pth")
        out[net] = root / f"{net}.pth"
    return out
