"""Where canonical Gaussians get their skinning weights: the three sources of the anchor methods.

* ``nearest`` (GauHuman): the nearest body vertex's weights, corrected by an MLP that adds
  log-offsets, so w' = softmax(log(w + 1e-9) + Δ(x)).
* ``voxel`` (GART): trilinear lookup in a frozen voxel grid of body weights spread by
  inverse-distance k-NN and smoothing, plus a learned additive correction grid.
* ``triplane`` (HUGS): a decoder reading a learned triplane feature, softmax(logits / 0.1),
  pulled toward the weights of the nearest body vertices by a loss.

Every source maps canonical points [N, 3] to weights [N, J] that sum to one.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor, nn
from torch.nn import functional as F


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
    """An axis-aligned box around the canonical body that grids and planes span.

    Args:
        vertices: canonical body vertices. [V, 3]
        padding: the box is this factor larger than the body's bounding box.
    """

    def __init__(self, vertices: Tensor, padding: float):
        super().__init__()
        lo, hi = vertices.min(0).values, vertices.max(0).values
        centre, half = (lo + hi) / 2, (hi - lo) / 2 * padding
        self.register_buffer("centre", centre, persistent=False)
        self.register_buffer("half_size", half.clamp_min(1e-6), persistent=False)

    def normalise(self, x: Tensor) -> Tensor:
        """Points to [-1, 1] box coordinates (grid_sample's convention). [N, 3]"""
        return (x - self.centre) / self.half_size

    def cell_centres(self, shape: tuple[int, int, int]) -> Tensor:
        """Centres of a [D, H, W] grid (D along z, H along y, W along x). [D·H·W, 3]"""
        D, H, W = shape
        axes = [(torch.arange(n, dtype=self.centre.dtype) + 0.5) / n * 2 - 1 for n in (W, H, D)]
        x, y, z = torch.meshgrid(*axes, indexing="xy")  # each [H, W, D]
        grid = torch.stack([x, y, z], -1).permute(2, 0, 1, 3).reshape(-1, 3)  # [D·H·W, 3] z-major
        return grid * self.half_size + self.centre


def sample_grid(volume: Tensor, coords: Tensor) -> Tensor:
    """Trilinear lookup. volume [C, D, H, W], coords in [-1, 1] (x, y, z) [N, 3] → [N, C]"""
    g = coords.to(volume.dtype)[None, :, None, None]  # [1, N, 1, 1, 3]
    out = F.grid_sample(volume[None], g, mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, :, 0, 0].T


class NearestWeights(nn.Module):
    """GauHuman: nearest canonical vertex's weights with a learned log-offset MLP.

    Args:
        vertices: canonical body vertices. [V, 3]
        weights: their skinning weights. [V, J]
        offset_mlp: learn the log-offsets (False: plain nearest-vertex weights).
        freqs, width, depth: the MLP's positional encoding and size.
    """

    def __init__(self, vertices: Tensor, weights: Tensor, offset_mlp: bool, freqs: int = 10, width: int = 128,
                 depth: int = 4):  # fmt: skip
        super().__init__()
        self.tree = cKDTree(vertices.detach().double().cpu().numpy())
        self.register_buffer("vertex_weights", weights.float(), persistent=False)
        self.freqs = freqs
        self.offsets = zero_last(mlp([3 + 6 * freqs] + [width] * depth + [weights.shape[1]])) if offset_mlp else None

    def forward(self, x: Tensor) -> Tensor:
        _, idx = self.tree.query(x.detach().double().cpu().numpy())
        w = self.vertex_weights[torch.as_tensor(idx, device=x.device)].to(x.dtype)  # [N, J]
        if self.offsets is None:
            return w
        delta = self.offsets(positional_encoding(x.detach(), self.freqs)).to(x.dtype)
        return torch.softmax(torch.log(w + 1e-9) + delta, -1)


def diffused_weight_grid(bounds: Bounds, shape: tuple[int, int, int], vertices: Tensor, weights: Tensor, k: int,
                         passes: int) -> Tensor:  # fmt: skip
    """GART's base grid: inverse-distance k-NN body weights, then box smoothing, renormalised.

    Returns:
        Weights per cell. [J, D, H, W]
    """
    cells = bounds.cell_centres(shape).double().numpy()  # [D·H·W, 3]
    dist, idx = cKDTree(vertices.detach().double().cpu().numpy()).query(cells, k=k)  # [M, k]
    inv = 1.0 / np.maximum(dist, 1e-8)
    w = (weights.double().cpu().numpy()[idx] * (inv / inv.sum(1, keepdims=True))[..., None]).sum(1)  # [M, J]
    grid = torch.as_tensor(w, dtype=torch.float32).T.reshape(-1, *shape)  # [J, D, H, W]
    for _ in range(passes):
        grid = F.avg_pool3d(grid[None], 3, stride=1, padding=1, count_include_pad=False)[0]
        grid = grid / grid.sum(0, keepdim=True).clamp_min(1e-8)
    return grid


def total_variation(volume: Tensor) -> Tensor:
    """Mean squared difference of neighbouring cells along each axis. volume [C, D, H, W]"""
    return sum(volume.diff(dim=d).pow(2).mean() for d in (1, 2, 3))


class VoxelWeights(nn.Module):
    """GART: frozen diffused body weights in a voxel grid plus a learned additive correction.

    Args:
        vertices, weights: canonical body vertices [V, 3] and their weights [V, J].
        resolution: H = W = resolution, D = resolution / 4 (the body is thin front to back).
        knn, passes: spreading of the base weights.
        extra_channels: channels beyond the body's joints (GART's latent bones), initialised
            to ``extra_init``.
    """

    def __init__(self, vertices: Tensor, weights: Tensor, resolution: int, knn: int, passes: int, extra_channels: int,
                 extra_init: float):  # fmt: skip
        super().__init__()
        self.bounds = Bounds(vertices, 1.2)
        shape = (max(1, resolution // 4), resolution, resolution)
        self.register_buffer("base", diffused_weight_grid(self.bounds, shape, vertices, weights, knn, passes),
                             persistent=False)  # fmt: skip
        J = weights.shape[1]
        self.correction = nn.Parameter(torch.zeros(J, *shape))
        self.extra = nn.Parameter(torch.full((extra_channels, *shape), extra_init)) if extra_channels else None

    def forward(self, x: Tensor) -> Tensor:
        """Weights over the body's joints then the extra channels. [N, J + K]"""
        u = self.bounds.normalise(x)
        # Sampling is linear in the grid, so the frozen base is sampled without autograd and
        # the full-grid sum base + correction is never formed.
        with torch.no_grad():
            base = sample_grid(self.base, u)
        parts = [base + sample_grid(self.correction, u)]
        if self.extra is not None:
            parts.append(sample_grid(self.extra, u))
        w = torch.cat(parts, -1).clamp_min(0).to(x.dtype)
        return w / w.sum(-1, keepdim=True).clamp_min(1e-8)


class TriplaneWeights(nn.Module):
    """HUGS: weights decoded from a triplane feature, softmax(logits / 0.1).

    Args:
        vertices, weights: canonical body vertices [V, 3] and their weights [V, J].
        resolution, channels: each of the three planes is [channels, resolution, resolution].
        width: the decoder's hidden width (two layers).
        prefit_steps: Adam steps fitting the decoder to the body weights at the canonical
            vertices before training (HUGS pre-fits its heads, see docs/methods.md).
    """

    temperature = 0.1

    def __init__(self, vertices: Tensor, weights: Tensor, resolution: int, channels: int, width: int,
                 prefit_steps: int):  # fmt: skip
        super().__init__()
        self.bounds = Bounds(vertices, 1.1)
        g = torch.Generator().manual_seed(0)
        self.planes = nn.Parameter(0.1 * torch.randn(3, channels, resolution, resolution, generator=g))
        self.decoder = mlp([3 * channels, width, width, weights.shape[1]], nn.GELU)
        self.prefit(vertices.detach().float(), weights.detach().float(), prefit_steps)

    def features(self, x: Tensor) -> Tensor:
        """Concatenated xy, xz, yz plane features. [N, 3C]"""
        u = self.bounds.normalise(x).to(self.planes.dtype)  # [N, 3]
        pairs = torch.stack([u[:, [0, 1]], u[:, [0, 2]], u[:, [1, 2]]])[:, :, None]  # [3, N, 1, 2]
        f = F.grid_sample(self.planes, pairs, mode="bilinear", padding_mode="border", align_corners=False)
        return f[..., 0].permute(2, 0, 1).reshape(x.shape[0], -1)  # [N, 3C]

    def forward(self, x: Tensor) -> Tensor:
        return torch.softmax(self.decoder(self.features(x)) / self.temperature, -1).to(x.dtype)

    def prefit(self, vertices: Tensor, weights: Tensor, steps: int) -> None:
        if steps <= 0:
            return
        opt = torch.optim.Adam(self.parameters(), lr=1e-2)
        for _ in range(steps):
            loss = F.mse_loss(self(vertices), weights)
            opt.zero_grad()
            loss.backward()
            opt.step()


def knn_weights(tree: cKDTree, vertex_weights: Tensor, x: Tensor, k: int) -> Tensor:
    """Mean skinning weights of the k nearest body vertices (HUGS's LBS target). [N, J]"""
    _, idx = tree.query(x.detach().double().cpu().numpy(), k=k)
    idx = torch.as_tensor(np.asarray(idx).reshape(len(x), -1), device=x.device)
    return vertex_weights[idx].mean(1).to(x.dtype)

