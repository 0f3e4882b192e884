"""Builders for densifier tests: hand-made Gaussian sets, step contexts, a stand-in deformer."""

from __future__ import annotations

import math
from types import SimpleNamespace

import torch

from avatarkit.densifiers import DENSIFIERS, Schedule, StepContext
from avatarkit.gaussians import GaussianSet

WIDTH = HEIGHT = 64

#: Densify at every even step from 1 to 100, no opacity reset, size pruning from step 1.
EVEN = Schedule(densify_from=1, densify_until=100, densify_every=2, opacity_reset_every=0, prune_big_after=0)


def gaussian_set(means, scales, quats=None, opacity=5.0, sh_dc=None, attrs=None, adam=True):
    """A GaussianSet with the given means [N, 3] and log-scales [N, 3]; opacity is a logit."""
    means = torch.as_tensor(means, dtype=torch.float32)
    n = means.shape[0]
    g = torch.Generator().manual_seed(n)
    params = {
        "means": means,
        "quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1) if quats is None else torch.as_tensor(quats).float(),
        "scales": torch.as_tensor(scales, dtype=torch.float32).expand(n, 3).clone(),
        "opacities": torch.as_tensor(opacity, dtype=torch.float32).expand(n).reshape(n, 1).clone(),
        "sh_dc": torch.randn(n, 1, 3, generator=g) if sh_dc is None else torch.as_tensor(sh_dc).float(),
        "sh_rest": torch.randn(n, 3, 3, generator=g),
    }
    gs = GaussianSet(params, attrs)
    opt = gs.make_optimizer({k: 1e-3 for k in params})
    if adam:
        prime_adam(gs, opt, params)
    return gs, opt


def prime_adam(gs, opt, params) -> None:
    """Gives every Adam moment a non-zero value, so that misaligned state would show, then
    puts the parameters back to ``params``."""
    sum((p.square() + p).sum() for p in gs.params.values()).backward()
    opt.step()
    opt.zero_grad()
    with torch.no_grad():
        for k, p in gs.params.items():
            p.copy_(params[k])


def context(gs, step=2, hot=None, grad=1.0, radii=1, deformer=None, error=None, means2d=None, schedule=EVEN,
            extent=1.0):  # fmt: skip
    """A step context; the Gaussians in ``hot`` (mask or indices; default all) get a pixel
    gradient of norm ``grad``·√2 in each axis (far over 3DGS's 2e-4 in NDC), the others 0."""
    n = len(gs)
    m2d = torch.full((1, n, 2), WIDTH / 2.0) if means2d is None else means2d.reshape(1, n, 2).clone()
    m2d.requires_grad_(True)
    mask = torch.ones(n, dtype=torch.bool) if hot is None else torch.zeros(n, dtype=torch.bool)
    if hot is not None:
        mask[hot] = True
    m2d.grad = (mask[None, :, None] * torch.full((1, n, 2), float(grad))).float()
    r = torch.as_tensor(radii, dtype=torch.int32).expand(n).reshape(1, n, 1).repeat(1, 1, 2)
    world = gs["scales"].detach().exp()  # the step's scales, before the densifier edits the set
    return StepContext(step=step, gaussians=gs, means2d=m2d, radii=r, world_scales_of=lambda: world,
                       width=WIDTH, height=HEIGHT,
                       extent=extent, schedule=schedule, deformer=deformer, error=error)  # fmt: skip


def body(vertices=None, regions=None, anchor="vertex"):
    """A stand-in deformer: canonical mesh ``vertices`` [V, 3] (None: face-local), region
    label per vertex [V] (or None), and each Gaussian's anchor vertex read from its
    ``anchor`` attribute."""
    return SimpleNamespace(
        body=SimpleNamespace(vertex_regions=regions),
        canonical_vertices=lambda: vertices,
        anchors=lambda gs: gs[anchor],
        attributes=lambda gs: gs.tensors(),
    )


def build(name, **overrides):
    return DENSIFIERS.build({"name": name, **overrides})


def iso(sigma):
    """Log-scales of an isotropic Gaussian of standard deviation ``sigma``. [3]"""
    return torch.full((3,), math.log(sigma))
