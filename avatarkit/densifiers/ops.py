"""Tensor helpers the densifiers share: children of splits, nearest neighbours, the KL
divergence between Gaussians, budgets, MCMC relocation.

Everything works on the per-Gaussian tensors of :meth:`GaussianSet.tensors` (detached), in
the space the Gaussians are stored in (canonical or face-local).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from avatarkit.rotations import quat_to_rotmat

def sample_in(gaussians: dict[str, Tensor]) -> Tensor:
    """One point drawn from each Gaussian N(means, R·diag(exp(scales))²·Rᵀ). [M, 3]

    The draw is R·(z ⊙ exp(s)) + μ with z ~ N(0, I) taken as ``torch.randn_like`` of the
    scales, in the Gaussians' order (gsplat draws the same way).
    """
    std = gaussians["scales"].exp()  # [M, 3]
    z = torch.randn_like(std)  # [M, 3]
    offset = (quat_to_rotmat(gaussians["quats"]) @ (z * std)[..., None]).squeeze(-1)  # [M, 3]
    return gaussians["means"] + offset


def split_children(parents: dict[str, Tensor], mask: Tensor, n: int, shrink: float) -> dict[str, Tensor]:
    """The ``n`` children of every masked parent: positions drawn from the parent, scale
    ÷ (shrink · n / 2) (÷1.6 for 3DGS's two children), every other tensor copied. A
    ``scale_multiplier`` (of decoded scales) is divided likewise.

    Args:
        parents: per-Gaussian tensors by name. [N, ...]
        mask: the parents to split. [N] bool
        n: children per parent.
        shrink: 3DGS's 1.6 for two children.

    Returns:
        Children, child c of the m-th masked parent at row c·M + m (gsplat's layout). [n·M, ...]
    """
    kids = {k: v[mask].repeat(n, *[1] * (v.dim() - 1)) for k, v in parents.items()}
    kids["means"] = sample_in(kids)
    kids["scales"] = kids["scales"] - math.log(shrink * n / 2)
    if "scale_multiplier" in kids:  # decoded scales (HUGS): the stored multiplier shrinks instead, ÷ 0.8·n
        kids["scale_multiplier"] = kids["scale_multiplier"] / (shrink * n / 2)
    return kids


def covariances(quats: Tensor, log_scales: Tensor) -> Tensor:
    """Σ = R·diag(exp(s))²·Rᵀ. [N, 3, 3]"""
    R = quat_to_rotmat(quats)  # [N, 3, 3]
    L = R * log_scales.exp()[..., None, :]  # [N, 3, 3] = R·S
    return L @ L.transpose(-1, -2)


def gaussian_kl(mu0: Tensor, q0: Tensor, s0: Tensor, mu1: Tensor, q1: Tensor, s1: Tensor) -> Tensor:
    """KL(N0 ‖ N1) of 3D Gaussians given by means, quaternions and log-scales.

    KL = ½ [tr(Σ1⁻¹Σ0) + (μ1−μ0)ᵀΣ1⁻¹(μ1−μ0) − 3 + ln det Σ1 − ln det Σ0], with
    Σ1⁻¹ = R1·S1⁻²·R1ᵀ and ln det Σ = 2 Σ s, so nothing is inverted numerically.

    Args:
        mu0, mu1: means. [N, 3]
        q0, q1: quaternions, wxyz, any norm. [N, 4]
        s0, s1: log-scales. [N, 3]

    Returns:
        The divergence of each pair. [N]
    """
    R1 = quat_to_rotmat(q1)  # [N, 3, 3]
    inv_std1 = torch.exp(-s1)  # [N, 3]
    # Σ0 and the offset in N1's principal frame, whitened by its scales.
    A = (R1.transpose(-1, -2) @ quat_to_rotmat(q0)) * s0.exp()[..., None, :]  # [N, 3, 3] = R1ᵀ·R0·S0
    A = A * inv_std1[..., :, None]  # [N, 3, 3] = S1⁻¹·R1ᵀ·R0·S0
    d = (R1.transpose(-1, -2) @ (mu1 - mu0)[..., None]).squeeze(-1) * inv_std1  # [N, 3]
    trace = A.square().sum((-1, -2))  # [N] = tr(Σ1⁻¹Σ0)
    mahalanobis = d.square().sum(-1)  # [N]
    log_det = 2 * (s1 - s0).sum(-1)  # [N] = ln det Σ1 − ln det Σ0
    return 0.5 * (trace + mahalanobis - 3 + log_det)


def nearest_other(points: Tensor, groups: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Each point's nearest other point, optionally only among points of its own group.

    A k-d tree (scipy) on the CPU. Groups become a fourth coordinate spaced farther apart
    than any two points, so a point's nearest neighbour lies in its own group whenever the
    group has another point.

    Args:
        points: positions. [N, 3]
        groups: group label of each point (e.g. the parent face); None: one group. [N]

    Returns:
        (index, distance); index -1 and distance inf where a point has no other point. [N]
    """
    n = points.shape[0]
    index = torch.full((n,), -1, dtype=torch.long)  # cpu: filled from the k-d tree's numpy results, moved once at the end
    dist = torch.full((n,), math.inf, dtype=points.dtype)  # cpu: filled from the k-d tree's numpy results, moved once at the end
    if n < 2:
        return index.to(points.device), dist.to(points.device)
    p = points.detach().cpu().double().numpy()
    gap = 2.0 * (float(np.linalg.norm(np.ptp(p, axis=0))) + 1.0)  # more than any in-group distance
    if groups is not None:
        p = np.hstack([p, groups.detach().cpu().double().numpy()[:, None] * gap])
    d, i = cKDTree(p).query(p, k=2, distance_upper_bound=gap / 2)  # [N, 2]; self is usually first
    first_is_self = i[:, 0] == np.arange(n)
    d = np.where(first_is_self, d[:, 1], d[:, 0])  # an exact duplicate may come before self
    i = np.where(first_is_self, i[:, 1], i[:, 0])
    found = np.isfinite(d)
    index[torch.from_numpy(found)] = torch.from_numpy(i[found]).long()  # cpu: the k-d tree's numpy results, into the CPU tensors above
    dist[torch.from_numpy(found)] = torch.from_numpy(d[found]).to(points.dtype)  # cpu: the k-d tree's numpy results, into the CPU tensors above
    return index.to(points.device), dist.to(points.device)


def nearest_distance(points: Tensor, targets: Tensor) -> Tensor:
    """Distance from each point to its nearest target (e.g. a body vertex), by a k-d tree. [N]

    Args:
        points: positions. [N, 3]
        targets: positions, V ≥ 1. [V, 3]
    """
    tree = cKDTree(targets.detach().cpu().double().numpy())
    d, _ = tree.query(points.detach().cpu().double().numpy(), k=1)
    return torch.from_numpy(d).to(device=points.device, dtype=points.dtype)


def within_budget(priority: Tensor, clone: Tensor, split: Tensor, room: int, split_cost: int) -> tuple[Tensor, Tensor]:
    """Keeps the highest-priority clones and splits whose net growth fits in ``room``.

    A clone adds one Gaussian, a split ``split_cost`` (children minus the parent). Candidates
    are taken in order of priority while the running growth stays within ``room``.

    Args:
        priority: larger first (e.g. the mean gradient). [N]
        clone, split: disjoint candidate masks. [N] bool
        room: how many Gaussians may be added.
        split_cost: net Gaussians added by one split.

    Returns:
        (clone, split), subsets of the inputs.
    """
    idx = torch.where(clone | split)[0]
    order = idx[torch.argsort(priority[idx], descending=True, stable=True)]  # [K]
    cost = torch.where(split[order], split_cost, 1)  # [K]
    chosen = torch.zeros_like(clone)
    chosen[order[torch.cumsum(cost, 0) <= room]] = True
    return clone & chosen, split & chosen


def allot(budget: int, scores: list[float], capacity: list[int]) -> list[int]:
    """Splits ``budget`` whole units over bins in proportion to ``scores``, at most
    ``capacity`` per bin; what a full bin cannot take goes to the others.

    Shares are rounded down, and a round where every share is below one hands single units
    to the largest shares, so the result sums to min(budget, capacity of bins with a score).
    """
    out = [0] * len(scores)
    left = budget
    while left > 0:
        open_ = [r for r, s in enumerate(scores) if s > 0 and out[r] < capacity[r]]
        if not open_:
            break
        total = sum(scores[r] for r in open_)
        quota = {r: left * scores[r] / total for r in open_}
        give = {r: min(int(quota[r]), capacity[r] - out[r]) for r in open_}
        if not any(give.values()):
            for r in sorted(open_, key=lambda r: -quota[r])[:left]:
                give[r] = 1
        for r, g in give.items():
            out[r] += g
        left -= sum(give.values())
    return out


def binomials(n_max: int) -> Tensor:
    """Pascal's triangle: C(n, k) at [n, k] for 0 ≤ k ≤ n < n_max, zero above. [n_max, n_max] float64"""
    table = torch.zeros(n_max, n_max, dtype=torch.float64)  # cpu: a small table built once; relocated() moves it with .to(o)
    for n in range(n_max):
        for k in range(n + 1):
            table[n, k] = math.comb(n, k)
    return table


def relocated(
    opacities: Tensor, scales: Tensor, copies: Tensor, binoms: Tensor, min_opacity: float
) -> tuple[Tensor, Tensor]:
    """Opacity and scale of each of N copies that together stand in for one Gaussian
    (3DGS-MCMC, Kheradmand et al. 2024, Eq. 9), as gsplat's ``relocation`` kernel.

    o' = 1 − (1 − o)^(1/N), clamped to [min_opacity, 1 − ε] (float32 ε) before the scale;
    s' = o / (Σ_{i=1..N} Σ_{k=0..i−1} C(i−1, k)·(−1)^k/√(k+1)·o'^(k+1)) · s. N is clamped to
    [1, n_max] with n_max = ``binoms.shape[0]``.

    Args:
        opacities: activated opacities of the sources. [M]
        scales: activated (linear) scales of the sources. [M, 3]
        copies: N of each source, the source included. [M] int
        binoms: :func:`binomials`. [n_max, n_max]

    Returns:
        (new opacities [M], new scales [M, 3]), in the inputs' dtype.
    """
    n_max = binoms.shape[0]
    o = opacities.double()
    n = copies.clamp(1, n_max).to(o)  # [M]
    eps = torch.finfo(torch.float32).eps
    new_o = (1 - (1 - o) ** (1.0 / n)).clamp(min_opacity, 1 - eps)  # [M]
    i = torch.arange(1, n_max + 1).to(o)  # [n_max] the outer sum's i
    k = torch.arange(n_max).to(o)  # [n_max]
    # term[m, k] = (−1)^k/√(k+1)·o'^(k+1); row i−1 of binoms holds C(i−1, k), zero for k > i−1.
    sign = 1.0 - 2.0 * (k % 2)  # [n_max] (−1)^k
    term = sign / torch.sqrt(k + 1.0) * new_o[:, None] ** (k + 1)  # [M, n_max]
    inner = term @ binoms.to(o).T  # [M, n_max]: Σ_k C(i−1, k)·term[k] for each i
    denom = (inner * (i[None, :] <= n[:, None])).sum(-1)  # [M]
    new_s = (o / denom)[:, None] * scales.double()
    return new_o.to(opacities.dtype), new_s.to(scales.dtype)


def overwrite_rows(gaussians, rows: Tensor, values: dict[str, Tensor]) -> None:
    """Writes ``values`` into rows ``rows`` of every per-Gaussian tensor and zeroes those
    rows' Adam moments, in place: the set keeps its size, order and parameter objects.

    Args:
        gaussians: the :class:`~avatarkit.gaussians.GaussianSet`.
        rows: indices to overwrite (repeats allowed when their values agree). [M] long
        values: every parameter and attribute, by name. [M, ...]
    """
    opt = gaussians.optimizer
    with torch.no_grad():  # the in-place write still bumps each tensor's version
        for name, p in gaussians.params.items():
            p[rows] = values[name].to(p)
            state = opt.state.get(p) if opt is not None else None
            for key in ("exp_avg", "exp_avg_sq"):
                if state and key in state:
                    state[key][rows] = 0
    for name, a in gaussians.attrs.items():
        a[rows] = values[name].to(a)
