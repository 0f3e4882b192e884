"""Where canonical Gaussians get their skinning weights: the three sources of the anchor methods.

* ``nearest`` (GauHuman): the nearest body vertex's weights, corrected by an MLP that adds
  log-offsets, so w' = softmax(log(w + 1e-9) + Δ(x)).
* ``voxel`` (GART): trilinear lookup in a frozen voxel grid of body weights spread by
  inverse-distance k-NN and diffusion, plus a learned additive correction grid; left
  unnormalised, as GART leaves them.
* ``triplane`` (HUGS): a decoder reading a learned triplane feature, softmax(logits / 0.1),
  pulled toward the weights of the nearest body vertices by a loss.

Every source maps canonical points [N, 3] to weights [N, J(+K)]; ``nearest`` and
``triplane`` sum to one. Each is an entry of the ``weight_source`` registry with a
``Config`` of its own, chosen by ``deformer/weights=<name>`` (a config group, avatarkit/conf/store.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor, nn
from torch.autograd.function import once_differentiable
from torch.nn import functional as F

from avatarkit.deformers.voxel_kernel import VoxelLookup
from avatarkit.registry import Registry


class WeightSource(nn.Module):
    """Skinning weights of canonical points, possibly learned.

    Args:
        cfg: the entry's ``Config``.
        vertices: canonical body vertices. [V, 3]
        weights: their skinning weights. [V, J]
    """

    Config: Any
    #: False where the weights need not sum to one (GART's voxel grid), which changes how
    #: the global translation is applied.
    normalised = True

    def __init__(self, cfg: Any, vertices: Tensor, weights: Tensor):
        super().__init__()
        self.cfg = cfg

    @property
    def extra_bones(self) -> int:
        """Channels beyond the body's joints, each weighting one latent bone (GART)."""
        return 0

    def regularisers(self) -> dict[str, Tensor]:
        """The source's own weighted loss terms (weights in its ``Config``); may be empty."""
        return {}


WEIGHT_SOURCES: Registry[WeightSource] = Registry("weight_source", WeightSource)


def positional_encoding(x: Tensor, freqs: int) -> Tensor:
    """NeRF's encoding: x and sin/cos of 2^k·x for k < freqs. [N, 3] → [N, 3 + 6·freqs]"""
    bands = 2.0 ** torch.arange(freqs, dtype=x.dtype, device=x.device)  # [L]
    xb = (x[..., None, :] * bands[:, None]).flatten(-2)  # [N, 3L]
    return torch.cat([x, torch.sin(xb), torch.cos(xb)], -1)


def zero_last(mlp: nn.Sequential) -> nn.Sequential:
    """Zeroes the last linear layer so the network's first output is exactly zero."""
    last = [m for m in mlp if isinstance(m, nn.Linear)][-1]
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    return mlp


def mlp(sizes: list[int], act: type[nn.Module] = nn.ReLU) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(act())
    return nn.Sequential(*layers)


class Bounds(nn.Module):
    """An axis-aligned box that grids and planes span, mapped to [-1, 1] per axis.

    Args:
        centre: the box centre. [3]
        half_size: half its size along x, y, z. [3]
    """

    def __init__(self, centre: Tensor, half_size: Tensor):
        super().__init__()
        self.register_buffer("centre", centre.float(), persistent=False)
        self.register_buffer("half_size", half_size.float().clamp_min(1e-6), persistent=False)

    @classmethod
    def gart(cls, vertices: Tensor, depth_ratio: float) -> Bounds:
        """GART's voxel box: a cube 1.2× the body's largest extent, its z side ÷ ``depth_ratio``. [V, 3]"""
        lo, hi = vertices.min(0).values, vertices.max(0).values
        half = (hi - lo).max() / 2 * 1.2
        return cls((lo + hi) / 2, torch.stack([half, half, half / depth_ratio]))

    @classmethod
    def cube(cls, vertices: Tensor, half: float) -> Bounds:
        """A cube of the given half size about the body's box centre, grown to 1.1× the body if it is larger."""
        lo, hi = vertices.min(0).values, vertices.max(0).values
        return cls((lo + hi) / 2, torch.full((3,), max(half, 1.1 * float((hi - lo).max()) / 2), device=vertices.device))

    def normalise(self, x: Tensor) -> Tensor:
        """Points to [-1, 1] box coordinates (grid_sample's convention). [N, 3]"""
        return (x - self.centre) / self.half_size

    def nodes(self, shape: tuple[int, int, int]) -> Tensor:
        """Nodes of a [D, H, W] grid whose corner nodes lie on the box's corners (D along z,
        H along y, W along x; grid_sample with ``align_corners=True``). [D·H·W, 3] z-major"""
        D, H, W = shape
        z, y, x = torch.meshgrid(*[torch.linspace(-1, 1, n, device=self.half_size.device) for n in (D, H, W)], indexing="ij")
        return torch.stack([x, y, z], -1).reshape(-1, 3) * self.half_size + self.centre


def sample_grid(volume: Tensor, coords: Tensor) -> Tensor:
    """Trilinear lookup between grid nodes. volume [C, D, H, W], coords in [-1, 1] (x, y, z) [N, 3] → [N, C]"""
    g = coords.to(volume.dtype)[None, :, None, None]  # [1, N, 1, 1, 3]
    out = F.grid_sample(volume[None], g, mode="bilinear", padding_mode="border", align_corners=True)
    return out[0, :, :, 0, 0].T


def sample_volume(base: Tensor, correction: Tensor, extra: Tensor, coords: Tensor) -> Tensor:
    """GART's lookup with ``grid_sample``: cat(base + correction, extra) at coords [N, 3].
    base, correction [J, D, H, W], extra [K, D, H, W] (K may be 0) → [N, J + K]

    Sampling is linear in the grid, so base and correction are sampled apart and the
    full-grid sum is never formed; the frozen base still passes its slope to the coords,
    as GART's lookup of the sum does.
    """
    return torch.cat([sample_grid(base, coords) + sample_grid(correction, coords), sample_grid(extra, coords)], -1)


class OffsetNet(nn.Module):
    """GauHuman's LBS-offset MLP: 4 ReLU layers of ``width`` with the encoded input
    concatenated again after the third, then a linear layer to J; PyTorch's default init.

    Args:
        in_dim: size of the encoded position.
        out_dim: J, the body's joints.
        width: hidden width.
    """

    def __init__(self, in_dim: int, out_dim: int, width: int = 128):
        super().__init__()
        self.hidden = nn.ModuleList([nn.Linear(in_dim, width), nn.Linear(width, width), nn.Linear(width, width),
                                     nn.Linear(width + in_dim, width)])  # fmt: skip
        self.out = nn.Linear(width, out_dim)

    def forward(self, h: Tensor) -> Tensor:
        """Log-weight offsets of encoded positions. [N, in_dim] → [N, J]"""
        z = h
        for i, layer in enumerate(self.hidden):
            z = torch.relu(layer(z))
            if i == 2:  # the skip: the encoding joins the third layer's output
                z = torch.cat([h, z], -1)
        return self.out(z)


@WEIGHT_SOURCES.register("nearest")
class NearestWeights(WeightSource):
    """GauHuman: nearest canonical vertex's weights with a learned log-offset MLP.

    The position's encoding has 10 frequencies (63 inputs), as GauHuman's.
    """

    @dataclass(frozen=True)
    class Config:
        offsets: bool = False  # GauHuman: learn the log-offset MLP (False: plain nearest-vertex weights)

    freqs = 10

    def __init__(self, cfg: Config, vertices: Tensor, weights: Tensor):
        super().__init__(cfg, vertices, weights)
        self.tree = cKDTree(vertices.detach().double().cpu().numpy())
        self.register_buffer("vertex_weights", weights.float(), persistent=False)
        self.offsets = OffsetNet(3 + 6 * self.freqs, weights.shape[1]) if cfg.offsets else None

    def forward(self, x: Tensor) -> Tensor:
        _, idx = self.tree.query(x.detach().double().cpu().numpy())
        w = self.vertex_weights[torch.as_tensor(idx, device=x.device)].to(x.dtype)  # [N, J]
        if self.offsets is None:
            return w
        delta = self.offsets(positional_encoding(x.detach(), self.freqs)).to(x.dtype)
        return torch.softmax(torch.log(w + 1e-9) + delta, -1)


def diffusion_pass(grid: Tensor) -> Tensor:
    """One of GART's smoothing passes: every interior cell moves 30% of the way to the mean of
    its 6 face neighbours (w ← (w − mean)·0.7 + mean; boundary cells keep their value), then
    every cell is renormalised to sum to one over the channels. [C, D, H, W]"""
    mean = (grid[:, 2:, 1:-1, 1:-1] + grid[:, :-2, 1:-1, 1:-1] + grid[:, 1:-1, 2:, 1:-1] + grid[:, 1:-1, :-2, 1:-1]
            + grid[:, 1:-1, 1:-1, 2:] + grid[:, 1:-1, 1:-1, :-2]) / 6  # fmt: skip
    out = grid.clone()
    out[:, 1:-1, 1:-1, 1:-1] = (grid[:, 1:-1, 1:-1, 1:-1] - mean) * 0.7 + mean
    return out / out.sum(0, keepdim=True)


def diffused_weight_grid(bounds: Bounds, shape: tuple[int, int, int], vertices: Tensor, weights: Tensor, k: int,
                         passes: int) -> Tensor:  # fmt: skip
    """GART's base grid: inverse-distance weights of the k nearest body vertices at every node
    (distances clamped to [1e-4, 1] m), then ``passes`` of :func:`diffusion_pass`.

    Returns:
        Weights per node. [J, D, H, W]
    """
    nodes = bounds.nodes(shape).double().cpu().numpy()  # [D·H·W, 3]
    dist, idx = cKDTree(vertices.detach().double().cpu().numpy()).query(nodes, k=k)  # [M, k]
    inv = 1.0 / np.clip(dist, 1e-4, 1.0).reshape(len(nodes), -1)
    idx = idx.reshape(len(nodes), -1)
    w = (weights.double().cpu().numpy()[idx] * (inv / inv.sum(1, keepdims=True))[..., None]).sum(1)  # [M, J]
    grid = torch.as_tensor(w, dtype=torch.float32, device=vertices.device).T.reshape(-1, *shape)  # [J, D, H, W]
    for _ in range(passes):
        grid = diffusion_pass(grid)
    return grid


class TotalVariation(torch.autograd.Function):
    """GART's TV with a hand-written backward: autograd's ``diff``/``abs``/``mean`` chain
    allocates five grid-sized tensors a step for the 24-channel correction grid; this writes
    the gradient into one. Where neighbours are equal the gradient is zero, as ``abs``'s."""

    @staticmethod
    def forward(ctx, volume: Tensor) -> Tensor:
        ctx.save_for_backward(volume)
        return sum(neighbour_differences(volume, d).abs_().mean() for d in (1, 2, 3)) / 3

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor) -> Tensor:
        (volume,) = ctx.saved_tensors
        out = torch.zeros_like(volume)
        for d in (1, 2, 3):
            n = volume.shape[d] - 1
            if not n:  # a single layer has no differences along d (their mean is NaN, as GART's)
                continue
            count = volume.numel() // (n + 1) * n  # the differences along d
            step = neighbour_differences(volume, d).sign_().mul_(grad / (3 * count))
            out.narrow(d, 1, n).add_(step)
            out.narrow(d, 0, n).sub_(step)
        return out


def neighbour_differences(volume: Tensor, dim: int) -> Tensor:
    """volume[i + 1] − volume[i] along ``dim``, a new tensor. [..., n − 1 along dim, ...]"""
    n = volume.shape[dim] - 1
    return volume.narrow(dim, 1, n) - volume.narrow(dim, 0, n)


def total_variation(volume: Tensor) -> Tensor:
    """GART's TV: the mean absolute difference of neighbouring cells along each axis, averaged
    over the three axes. volume [C, D, H, W]"""
    return TotalVariation.apply(volume)


class Magnitude(torch.autograd.Function):
    """GART's magnitude term with a hand-written backward. ``norm(dim=0)`` reduces across the
    channel planes cell by cell, 12 ms at 4 × 16 × 64 × 64 (the latent channels), where
    squaring and summing the planes is one contiguous pass; its gradient v / (M·‖v‖) is one
    grid-sized tensor, zero where a cell's norm is zero, as ``norm``'s."""

    @staticmethod
    def forward(ctx, volume: Tensor) -> Tensor:
        norms = volume.reshape(volume.shape[0], -1).square().sum(0).sqrt_()  # [D·H·W]
        ctx.save_for_backward(volume, norms)
        return norms.mean()

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor) -> Tensor:
        volume, norms = ctx.saved_tensors
        scale = torch.where(norms > 0, grad / (norms.numel() * norms), 0.0)  # [D·H·W]
        return volume * scale.view(1, *volume.shape[1:])


def magnitude(volume: Tensor) -> Tensor:
    """GART's magnitude term: the L2 norm over channels, averaged over cells. volume [C, D, H, W]"""
    return Magnitude.apply(volume)


@WEIGHT_SOURCES.register("voxel")
class VoxelWeights(WeightSource):
    """GART: frozen diffused body weights in a voxel grid plus a learned additive correction.

    Weights are used as sampled, unnormalised, as GART uses them: the base sums to one, the
    correction and the latent-bone channels (initialised to 1e-4) add to that.
    """

    @dataclass(frozen=True)
    class Config:
        resolution: int = 64  # H = W = resolution, D = resolution / 4 (the body is thin front to back)
        knn: int = 30  # body vertices spread to each node, by inverse distance
        smoothing: int = 30  # diffusion passes over the spread weights
        tv: float = 0.0  # GART: λ·TV of the correction grid
        magnitude: float = 0.0  # GART: λ·magnitude of the correction grid
        latent_bones: int = 0  # GART: channels beyond the body's joints, one per latent bone
        latent_tv: float = 0.0  # GART: λ·TV of the latent-bone channels
        latent_magnitude: float = 0.0  # GART: λ·magnitude of the latent-bone channels

    normalised = False
    extra_init = 1e-4

    def __init__(self, cfg: Config, vertices: Tensor, weights: Tensor):
        super().__init__(cfg, vertices, weights)
        res = cfg.resolution
        shape = (max(1, res // 4), res, res)
        self.bounds = Bounds.gart(vertices, shape[1] / shape[0])
        base = diffused_weight_grid(self.bounds, shape, vertices, weights, cfg.knn, cfg.smoothing)  # [J, D, H, W]
        self.register_buffer("base", base, persistent=False)
        J, K = weights.shape[1], cfg.latent_bones
        self.correction = nn.Parameter(base.new_zeros(J, *shape))
        self.extra = nn.Parameter(base.new_full((K, *shape), self.extra_init)) if K else None

    @property
    def extra_bones(self) -> int:
        return self.cfg.latent_bones

    def regularisers(self) -> dict[str, Tensor]:
        """GART's TV and magnitude terms of the correction grid and the latent-bone channels."""
        cfg, terms = self.cfg, {}
        if cfg.tv:
            terms["voxel_tv"] = cfg.tv * total_variation(self.correction)
        if cfg.magnitude:
            terms["voxel_correction"] = cfg.magnitude * magnitude(self.correction)
        if self.extra is not None:
            if cfg.latent_tv:
                terms["latent_tv"] = cfg.latent_tv * total_variation(self.extra)
            if cfg.latent_magnitude:
                terms["latent_magnitude"] = cfg.latent_magnitude * magnitude(self.extra)
        return terms

    def forward(self, x: Tensor) -> Tensor:
        """Weights over the body's joints then the extra channels. [N, J + K]"""
        u = self.bounds.normalise(x)
        extra = self.extra if self.extra is not None else self.base.new_zeros((0, *self.base.shape[1:]))
        if u.device.type == "cpu":  # one pass over the volume packed channel-last (voxel_kernel)
            return VoxelLookup.apply(u, self.base, self.correction, extra).to(x.dtype)
        return sample_volume(self.base, self.correction, extra, u).to(x.dtype)


class SkinningDecoder(nn.Module):
    """HUGS's deformation head: two GELU layers, a weight-normed layer, GELU, a linear layer to
    J logits and GELU on the logits; PyTorch's default init.

    Args:
        in_dim: the triplane feature size.
        out_dim: J.
        width: hidden width.
    """

    def __init__(self, in_dim: int, out_dim: int, width: int = 128):
        super().__init__()
        self.net = mlp([in_dim, width, width], nn.GELU)
        self.skinning_linear = nn.utils.parametrizations.weight_norm(nn.Linear(width, width))
        self.skinning = nn.Linear(width, out_dim)

    def forward(self, f: Tensor) -> Tensor:
        """Logits. [N, in_dim] → [N, J]"""
        h = F.gelu(self.net(f))
        return F.gelu(self.skinning(F.gelu(self.skinning_linear(h))))


@WEIGHT_SOURCES.register("triplane")
class TriplaneWeights(WeightSource):
    """HUGS: weights decoded from a triplane feature, softmax(logits / 0.1).

    The planes span HUGS's ±1 m cube (centred on the body here); the decoder's hidden width
    is 128, as HUGS's.
    """

    @dataclass(frozen=True)
    class Config:
        resolution: int = 256  # each of the three planes is [channels, resolution, resolution]
        channels: int = 32
        prefit_steps: int = 200  # Adam steps fitting it to the body weights at the canonical vertices (HUGS pre-fits)

    temperature = 0.1
    width = 128

    def __init__(self, cfg: Config, vertices: Tensor, weights: Tensor):
        super().__init__(cfg, vertices, weights)
        self.bounds = Bounds.cube(vertices, 1.0)
        g = torch.Generator().manual_seed(0)
        planes = torch.randn(3, cfg.channels, cfg.resolution, cfg.resolution, generator=g)  # cpu: the CPU generator, at load; moved by .to(device)
        self.planes = nn.Parameter(planes)
        self.decoder = SkinningDecoder(3 * cfg.channels, weights.shape[1], self.width)
        self.prefit(vertices.detach().float(), weights.detach().float(), cfg.prefit_steps)

    def features(self, x: Tensor) -> Tensor:
        """Concatenated xy, xz, yz plane features. [N, 3C]"""
        u = self.bounds.normalise(x).to(self.planes.dtype)  # [N, 3]
        pairs = torch.stack([u[:, [0, 1]], u[:, [0, 2]], u[:, [1, 2]]])[:, :, None]  # [3, N, 1, 2]
        f = F.grid_sample(self.planes, pairs, mode="bilinear", padding_mode="border", align_corners=True)
        return f[..., 0].permute(2, 0, 1).reshape(x.shape[0], -1)  # [N, 3C]

    def forward(self, x: Tensor) -> Tensor:
        return self.from_features(self.features(x)).to(x.dtype)

    def from_features(self, f: Tensor) -> Tensor:
        """Weights from triplane features. [N, 3C] → [N, J]"""
        return torch.softmax(self.decoder(f) / self.temperature, -1)

    def prefit(self, vertices: Tensor, weights: Tensor, steps: int) -> None:
        if steps <= 0:
            return
        opt = torch.optim.Adam(self.parameters(), lr=1e-2)
        for _ in range(steps):
            loss = F.mse_loss(self(vertices), weights)
            opt.zero_grad()
            loss.backward()
            opt.step()


def topk_weights(tree: cKDTree, vertex_weights: Tensor, x: Tensor, k: int) -> Tensor:
    """HUGS's LBS target: the weights of the k nearest body vertices, blended by exp(−d²) (d in
    m) over those whose weights are within an L1 distance of 0.02·ln(1/0.9) ≈ 0.0021 of the
    nearest one's (HUGS's confidence exp(−Σ|w − w₀|/(2·0.1²)) > 0.9). [N, J]"""
    d, idx = tree.query(x.detach().double().cpu().numpy(), k=k)
    d = torch.as_tensor(np.asarray(d).reshape(len(x), -1), dtype=vertex_weights.dtype, device=x.device)
    idx = torch.as_tensor(np.asarray(idx).reshape(len(x), -1), device=x.device)
    w = vertex_weights[idx]  # [N, k, J]
    confident = torch.exp(-(w - w[:, :1]).abs().sum(-1) / (2 * 0.1**2)) > 0.9  # [N, k]; the nearest always is
    blend = torch.exp(-(d**2)) * confident
    blend = blend / blend.sum(1, keepdim=True)
    return torch.einsum("nk,nkj->nj", blend, w).to(x.dtype)
