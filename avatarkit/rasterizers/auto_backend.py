"""The ``auto`` backend, every run's default: the fastest backend for the device the
Gaussians are on, chosen at each render.

``cpu`` (numba) for CPU tensors, ``gsplat`` for CUDA tensors where gsplat is installed, and
the pure-PyTorch ``torch`` backend on any other device (or CUDA without gsplat). A run
trained on a GPU therefore renders with ``cpu`` when it is evaluated on a CPU, and the
other way round, with no setting changed.
"""

from __future__ import annotations

import importlib.util

import torch

from avatarkit.rasterizers.base import RASTERIZERS, RasterInputs, Rasterizer, RasterSettings, RenderOutput


def backend_for(device: torch.device) -> str:
    """The backend ``auto`` renders tensors on ``device`` with."""
    if device.type == "cpu":
        return "cpu"
    if device.type == "cuda" and importlib.util.find_spec("gsplat") is not None:
        return "gsplat"
    return "torch"


@RASTERIZERS.register("auto")
class AutoRasterizer(Rasterizer):
    """Renders through :func:`backend_for` the inputs' device, each backend built once."""

    def __init__(self, config=None):
        super().__init__(config)
        self._backends: dict[str, Rasterizer] = {}

    def backend(self, device: torch.device) -> Rasterizer:
        """The backend for ``device``, built on first use."""
        name = backend_for(device)
        if name not in self._backends:
            self._backends[name] = RASTERIZERS.build({"name": name})
        return self._backends[name]

    def render(self, inputs: RasterInputs, settings: RasterSettings) -> RenderOutput:
        return self.backend(inputs.means.device).render(inputs, settings)
