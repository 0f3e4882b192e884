"""Contract of every registered rasterizer."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from avatarkit.errors import AvatarkitError
from avatarkit.rasterizers import RASTERIZERS, RasterInputs, Rasterizer, RasterSettings, RenderMeta, RenderOutput, backend_for, rasterize
from avatarkit.rasterizers.gsplat_backend import load_gsplat

from .scenes import random_scene


def gsplat_available() -> bool:
    try:
        load_gsplat()
    except AvatarkitError:
        return False
    return True


def test_builtin_backends_are_registered():
    assert {"torch", "cpu", "gsplat", "auto"} <= set(RASTERIZERS.names())


def test_auto_picks_the_backend_of_the_device(monkeypatch):
    import importlib.util

    assert backend_for(torch.device("cpu")) == "cpu"
    assert backend_for(torch.device("meta")) == "torch"  # any other device: pure PyTorch
    found = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "gsplat" else found(name, *a))
    assert backend_for(torch.device("cuda", 0)) == "torch"  # CUDA without gsplat
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: object() if name == "gsplat" else found(name, *a))
    assert backend_for(torch.device("cuda", 0)) == "gsplat"


def test_auto_renders_cpu_tensors_as_the_cpu_backend():
    scene = random_scene(seed=0)
    inputs = RasterInputs(**scene, backgrounds=torch.ones(2, 3))
    auto = RASTERIZERS.build({"name": "auto"})(inputs, RasterSettings())
    cpu = RASTERIZERS.build({"name": "cpu"})(inputs, RasterSettings())
    assert torch.equal(auto.colors, cpu.colors) and torch.equal(auto.alphas, cpu.alphas)


@pytest.mark.parametrize("name", RASTERIZERS.names())
def test_contract(name):
    cls = RASTERIZERS.get(name)
    assert issubclass(cls, Rasterizer)
    assert dataclasses.is_dataclass(cls.Config) and cls.Config.__dataclass_params__.frozen
    if name == "gsplat" and not gsplat_available():
        with pytest.raises(AvatarkitError, match=r"'cpu'.*'torch'"):
            RASTERIZERS.build({"name": name})
        return
    backend = RASTERIZERS.build({"name": name})
    device = "cuda" if name == "gsplat" else "cpu"
    scene = {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in random_scene(seed=0).items()}
    inputs = RasterInputs(**scene, backgrounds=torch.ones(2, 3, device=device))
    out = backend(inputs, RasterSettings(render_mode="RGB+D"))
    assert isinstance(out, RenderOutput) and isinstance(out.meta, RenderMeta)
    assert out.colors.shape == (2, 30, 40, 3) and out.depths.shape == out.alphas.shape == (2, 30, 40, 1)
    assert out.meta.radii.shape == (2, 40, 2) and out.meta.radii.dtype == torch.int32
    assert out.meta.means2d.shape == (2, 40, 2) and (out.meta.width, out.meta.height, out.meta.n_cameras) == (40, 30, 2)
    colors, alphas, meta = out.as_gsplat()  # the functional API's tuple: depth as the last channel
    assert colors.shape == (2, 30, 40, 4) and torch.equal(colors[..., 3:], out.depths) and meta["radii"] is out.meta.radii


def test_unknown_config_key_is_a_clear_error():
    with pytest.raises(AvatarkitError, match="unknown key"):
        RASTERIZERS.build({"name": "cpu", "tile": 8})
    with pytest.raises(AvatarkitError, match="unknown rasterizer"):
        rasterize(**random_scene(), backend="nope")


@pytest.mark.parametrize("bad", [dict(render_mode="RGBD"), dict(rasterize_mode="mip"), dict(sh_degree=4)])
def test_bad_arguments_are_clear_errors(bad):
    scene = random_scene()
    if "sh_degree" in bad:
        scene["colors"] = torch.zeros(40, 16, 3)
    with pytest.raises(AvatarkitError):
        rasterize(**scene, **bad, backend="cpu")
