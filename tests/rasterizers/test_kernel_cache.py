"""The cpu backend says when it is about to compile its kernels, once per process."""

from __future__ import annotations

import torch

from avatarkit.numba_runtime import cache as kernel_cache
from avatarkit.rasterizers import rasterize


def test_kernel_list_holds_the_called_kernels_only():
    names = {k.py_func.__name__ for k in kernel_cache.kernels()}
    assert {"bin_intersections", "forward_worker", "backward_worker"} <= names
    assert "next_item" not in names  # inlined into its callers: no cache entry of its own
    assert kernel_cache.cold() in (True, False)  # this numba's cache index is readable


def test_announces_compilation_once_per_process(monkeypatch, capsys):
    monkeypatch.setattr(kernel_cache, "_announced", type(kernel_cache._announced)())
    monkeypatch.setattr(kernel_cache, "cold", lambda: True)
    means = torch.tensor([[0.0, 0.0, 3.0]])
    args = dict(quats=torch.tensor([[1.0, 0, 0, 0]]), scales=torch.full((1, 3), 0.1), opacities=torch.ones(1),
                colors=torch.ones(1, 3), viewmats=torch.eye(4)[None],
                Ks=torch.tensor([[[8.0, 0, 4], [0, 8.0, 4], [0, 0, 1]]]), width=8, height=8, backend="cpu")  # fmt: skip
    rasterize(means, **args)
    rasterize(means, **args)
    err = capsys.readouterr().err
    assert err.count("compiling the cpu kernels") == 1 and "cached in" in err


def test_warm_cache_stays_silent(monkeypatch, capsys):
    monkeypatch.setattr(kernel_cache, "_announced", type(kernel_cache._announced)())
    monkeypatch.setattr(kernel_cache, "cold", lambda: False)
    kernel_cache.announce()
    assert capsys.readouterr().err == ""
