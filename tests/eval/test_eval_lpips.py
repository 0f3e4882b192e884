"""LPIPS: file plumbing with random weights, agreement with an explicit reference and the lpips package."""

from __future__ import annotations

import importlib.util
import pickle
import sys
import types
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from avatarkit.errors import AvatarkitError
from avatarkit.eval import lpips as lp

from lpips_nets import ALEX_FEATURES, HEAD_CHANNELS, features, vgg_features


def reference_lpips(net: str, state: dict, heads: dict, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """LPIPS v0.1 written out from the paper's recipe, layer by layer from the state dicts. [B]"""
    shift = torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1)
    scale = torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1)
    layers = ALEX_FEATURES if net == "alex" else vgg_features()
    relus = [i for i, l in enumerate(layers) if l[0] == "relu"]
    taps = [relus[j] for j in ([0, 1, 2, 3, 4] if net == "alex" else [1, 3, 6, 9, 12])]  # last ReLU of each block
    total = torch.zeros(x.shape[0])
    hx, hy = (x - shift) / scale, (y - shift) / scale
    k = 0
    for i, layer in enumerate(layers[: taps[-1] + 1]):
        if layer[0] == "conv":
            w, b = state[f"features.{i}.weight"], state[f"features.{i}.bias"]
            hx, hy = (F.conv2d(h, w, b, stride=layer[4], padding=layer[5]) for h in (hx, hy))
        elif layer[0] == "relu":
            hx, hy = hx.clamp_min(0), hy.clamp_min(0)
        else:
            hx, hy = (F.max_pool2d(h, layer[1], layer[2]) for h in (hx, hy))
        if i in taps:
            nx = hx / (hx.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            ny = hy / (hy.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            w = heads[f"lin{k}.model.1.weight"]  # [1, C, 1, 1]
            total += F.conv2d((nx - ny) ** 2, w).mean((1, 2, 3))
            k += 1
    return total


def _images(seed: int = 0, shape=(2, 3, 40, 36)) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(shape, generator=g) * 2 - 1
    return x, (x + 0.3 * torch.randn(shape, generator=g)).clamp(-1, 1)


@pytest.mark.parametrize("net", ["alex", "vgg"])
def test_lpips_matches_an_explicit_reference(net, lpips_weights):
    model, record = lp.load_lpips(net, str(lpips_weights[net]), str(lpips_weights["heads"]))
    assert model is not None and record["backbone"] == str(lpips_weights[net])
    state = torch.load(lpips_weights[net], weights_only=True)
    heads = torch.load(lpips_weights["heads"] / f"{net}.pth", weights_only=True)
    x, y = _images()
    ours, ref = model(x, y), reference_lpips(net, state, heads, x, y)
    assert ours.shape == (2,) and (ours > 0).all()
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(model(x, x), torch.zeros(2), atol=1e-7, rtol=0)
    torch.testing.assert_close(model(x, y), model(y, x), rtol=1e-5, atol=1e-7)


def _fake_torchvision(monkeypatch, states: dict[str, dict]) -> None:
    """A stand-in ``torchvision.models`` whose alexnet/vgg16 carry the given ``features`` weights."""
    def maker(net):
        def build(pretrained=False, **_):
            model = types.SimpleNamespace(features=features(net))
            model.features.load_state_dict({k[len("features."):]: v for k, v in states[net].items() if k.startswith("features.")})
            return model
        return build

    models = types.ModuleType("torchvision.models")
    models.alexnet, models.vgg16, models.squeezenet1_1 = maker("alex"), maker("vgg"), None
    tv = types.ModuleType("torchvision")
    tv.models = models
    monkeypatch.setitem(sys.modules, "torchvision", tv)
    monkeypatch.setitem(sys.modules, "torchvision.models", models)
    for name in [m for m in sys.modules if m == "lpips" or m.startswith("lpips.")]:
        monkeypatch.delitem(sys.modules, name)


@pytest.mark.skipif(importlib.util.find_spec("lpips") is None, reason="the lpips package is not installed "
                    "(pip install --no-deps lpips)")  # fmt: skip
@pytest.mark.parametrize("net", ["alex", "vgg"])
def test_lpips_matches_the_lpips_package_with_the_same_weights(net, lpips_weights, monkeypatch):
    """The package's own code (scaling, slicing, normalisation, heads) on our random trunk and its shipped heads."""
    states = {n: torch.load(lpips_weights[n], weights_only=True) for n in ("alex", "vgg")}
    _fake_torchvision(monkeypatch, states)
    import lpips  # noqa: PLC0415  (imports the stand-in torchvision)

    ref = lpips.LPIPS(net=net, pnet_rand=True, verbose=False)  # heads: the package's weights/v0.1
    model, record = lp.load_lpips(net, str(lpips_weights[net]), None)  # heads found in the package folder
    assert Path(record["heads"]).parent.name == "v0.1" and Path(record["heads"]).name == f"{net}.pth"
    x, y = _images(1, (2, 3, 40, 32))
    with torch.no_grad():
        expected = ref(x, y).flatten()
        expected_unscaled = ref(x * 0.5 + 0.5, y * 0.5 + 0.5, normalize=True).flatten()
    torch.testing.assert_close(model(x, y), expected, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(model(x, y), expected_unscaled, rtol=1e-4, atol=1e-6)


def test_missing_weights_skip_with_instructions(monkeypatch, tmp_path, lpips_weights):
    for env in (*lp.ENV_BACKBONE.values(), lp.ENV_HEADS):
        monkeypatch.delenv(env, raising=False)
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    monkeypatch.setattr(lp, "_installed_heads_dir", lambda: None)
    model, record = lp.load_lpips("alex")
    assert model is None
    assert "lpips.alex=" in record["skipped"] and "AVATARKIT_LPIPS_ALEX" in record["skipped"]
    assert "alexnet-owt-7be5be79.pth" in record["skipped"] and "never downloads" in record["skipped"]
    model, record = lp.load_lpips("vgg", str(lpips_weights["vgg"]))
    assert model is None and "pip install --no-deps lpips" in record["skipped"] and "lpips.heads=" in record["skipped"]
    # The environment and torch's hub cache are the fallbacks, in that order.
    monkeypatch.setenv("AVATARKIT_LPIPS_ALEX", str(lpips_weights["alex"]))
    monkeypatch.setenv("AVATARKIT_LPIPS_HEADS", str(lpips_weights["heads"]))
    model, record = lp.load_lpips("alex")
    assert model is not None and record["backbone"] == str(lpips_weights["alex"])
    hub = tmp_path / "hub" / "checkpoints"
    hub.mkdir(parents=True)
    (hub / "vgg16-397923af.pth").write_bytes(lpips_weights["vgg"].read_bytes())
    assert lp.find_backbone("vgg", None) == hub / "vgg16-397923af.pth"


def test_bad_weight_files_name_the_file_and_key(tmp_path, lpips_weights):
    state = torch.load(lpips_weights["alex"], weights_only=True)
    del state["features.3.weight"]
    torch.save(state, tmp_path / "missing.pth")
    with pytest.raises(AvatarkitError, match=r"missing.pth: key 'features.3.weight' missing"):
        lp.load_lpips("alex", str(tmp_path / "missing.pth"), str(lpips_weights["heads"]))
    with pytest.raises(AvatarkitError, match=r"'features.0.weight' has shape \[64, 3, 11, 11\], expected \[64, 3, 3, 3\]"):
        lp.load_lpips("vgg", str(lpips_weights["alex"]), str(lpips_weights["heads"]))
    with pytest.raises(AvatarkitError, match="heads of another trunk"):
        lp.load_lpips("alex", str(lpips_weights["alex"]), str(lpips_weights["heads"] / "vgg.pth"))
    with open(tmp_path / "evil.pth", "wb") as f:
        pickle.dump(types.SimpleNamespace(a=1), f)  # objects are never unpickled
    with pytest.raises(AvatarkitError, match="evil.pth: not a readable torch state dict"):
        lp.load_lpips("alex", str(tmp_path / "evil.pth"), str(lpips_weights["heads"]))
    with pytest.raises(AvatarkitError, match="nope.pth: file missing"):
        lp.load_lpips("alex", str(tmp_path / "nope.pth"), str(lpips_weights["heads"]))
    model, _ = lp.load_lpips("alex", str(lpips_weights["alex"]), str(lpips_weights["heads"]))
    with pytest.raises(AvatarkitError, match="at least 31 pixels"):
        model(torch.zeros(1, 3, 20, 64), torch.zeros(1, 3, 20, 64))
    assert set(HEAD_CHANNELS) == set(lp.NETS)
