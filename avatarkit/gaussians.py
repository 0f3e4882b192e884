"""Gaussians: the trainable set (parameters + per-Gaussian attributes + optimiser state) and
the world-space batch that a rasterizer renders."""

from __future__ import annotations

from dataclasses import dataclass
import torch
from torch import Tensor, nn

from avatarkit.rotations import quat_to_rotmat, rotmat_to_quat

#: Degree-0 real spherical harmonic, Y_0^0; rgb = 0.5 + SH_C0 · f_dc.
SH_C0 = 0.28209479177387814


def inverse_sigmoid(x: Tensor) -> Tensor:
    return torch.log(x / (1 - x))


@dataclass(kw_only=True)
class Gaussians:
    """World-space Gaussians of one frame, activated, as a rasterizer takes them.

    The shape has two forms, one subclass each: :class:`QuatScaleGaussians` (a rotation and
    three scales) and :class:`CovarianceGaussians` (a 3×3 covariance, where a deformer
    pushes a general linear map into Σ). Code that needs one form asks for it
    (:meth:`quat_scale`, :meth:`axis_scales`), never tests fields for None.

    ``sh_frames``, where set, says that the SH coefficients are expressed in a per-Gaussian
    frame (GART): the colour seen along a world direction d is SH(frameᵀ·d), evaluated
    outside the rasterizer.
    """

    means: Tensor  # [N, 3]
    opacities: Tensor  # [N]
    sh: Tensor  # [N, K, 3]
    sh_frames: Tensor | None = None  # [N, 3, 3], columns = the frame's axes in world space

    def raster_shape(self) -> dict[str, Tensor | None]:
        """The shape as ``RasterInputs`` takes it: ``quats`` and ``scales``, or ``covars``."""
        raise NotImplementedError

    def quat_scale(self) -> tuple[Tensor, Tensor]:
        """Unit quaternions, wxyz [N, 4], and linear scales [N, 3] (as 3DGS files store them)."""
        raise NotImplementedError

    def covariances(self) -> Tensor:
        """Σ of each Gaussian. [N, 3, 3]"""
        raise NotImplementedError

    def axis_scales(self) -> Tensor:
        """The standard deviation along each principal axis, detached (densifiers' size tests). [N, 3]"""
        raise NotImplementedError


@dataclass(kw_only=True)
class QuatScaleGaussians(Gaussians):
    quats: Tensor  # [N, 4] wxyz
    scales: Tensor  # [N, 3] linear

    def raster_shape(self) -> dict[str, Tensor | None]:
        return {"quats": self.quats, "scales": self.scales, "covars": None}

    def quat_scale(self) -> tuple[Tensor, Tensor]:
        return torch.nn.functional.normalize(self.quats, dim=-1), self.scales

    def covariances(self) -> Tensor:
        L = quat_to_rotmat(torch.nn.functional.normalize(self.quats, dim=-1)) * self.scales[..., None, :]  # R·S
        return L @ L.transpose(-1, -2)

    def axis_scales(self) -> Tensor:
        return self.scales.detach()


@dataclass(kw_only=True)
class CovarianceGaussians(Gaussians):
    covars: Tensor  # [N, 3, 3]

    def raster_shape(self) -> dict[str, Tensor | None]:
        return {"quats": None, "scales": None, "covars": self.covars}

    def quat_scale(self) -> tuple[Tensor, Tensor]:
        # float64 eigenvectors: float32's lose the axes of nearly round or very thin Gaussians
        quats, scales = covariance_to_quat_scale(self.covars.double())
        return quats.to(self.covars.dtype), scales.to(self.covars.dtype)

    def covariances(self) -> Tensor:
        return self.covars

    def axis_scales(self) -> Tensor:
        return torch.linalg.eigvalsh(self.covars.detach()).clamp_min(0).sqrt()


def covariance_to_quat_scale(covars: Tensor) -> tuple[Tensor, Tensor]:
    """Rotation and scales of covariances: Σ = R·diag(s²)·Rᵀ with det R = +1.

    The eigenvectors (one flipped where needed so det = +1) give the quaternion, the square
    roots of the eigenvalues the scales; Σ = R·S²·Rᵀ holds exactly, whatever matrix made Σ.

    Args:
        covars: symmetric positive semi-definite matrices (symmetrised here). [N, 3, 3]

    Returns:
        Unit quaternions, wxyz [N, 4], and scales (standard deviations) [N, 3].
    """
    sym = 0.5 * (covars + covars.transpose(-1, -2))  # [N, 3, 3]
    evals, evecs = torch.linalg.eigh(sym)  # [N, 3], [N, 3, 3] (columns)
    flip = torch.linalg.det(evecs) < 0  # [N]
    evecs = torch.where(flip[:, None, None], evecs * evecs.new_tensor([1.0, 1.0, -1.0]), evecs)
    return rotmat_to_quat(evecs), evals.clamp_min(0).sqrt()


def fused_adam(groups: list[dict], eps: float) -> torch.optim.Adam:
    """Adam with PyTorch's fused kernel: one pass over each tensor instead of a dozen ops
    (docs/benchmarks.md), or the per-op path where this torch or device has none. Both
    compute the same elementwise update up to float rounding; groups added later (the
    deformer's networks) take the fused kernel too."""
    devices = {p.device.type for group in groups for p in group["params"]}
    # PyTorch's fused kernels exist for these devices; elsewhere its check comes only at the first step.
    if hasattr(torch.autograd.graph, "increment_version") and devices <= {"cpu", "cuda"}:  # torch >= 2.1
        try:
            return _FusedAdam(groups, lr=0.0, eps=eps, fused=True)
        except (RuntimeError, TypeError):  # torch < 2.4 on CPU, or a device without the kernel
            pass
    return torch.optim.Adam(groups, lr=0.0, eps=eps)


class _FusedAdam(torch.optim.Adam):
    """Fused Adam that marks the parameters it wrote as changed.

    The fused kernel updates them in place without bumping their version counters, which
    results cached for unchanged tensors rely on (``LBS.weights``: HUGS would reuse the last
    step's freed graph).
    """

    def step(self, closure=None):
        loss = super().step(closure)
        stepped = [p for group in self.param_groups for p in group["params"] if p.grad is not None]
        torch.autograd.graph.increment_version(stepped)
        return loss


class GaussianSet(nn.Module):
    """The per-Gaussian state a method trains: named parameters and non-trainable attributes.

    Every tensor's first dimension is the Gaussian index. Densifiers grow and shrink the set
    through :meth:`append`, :meth:`keep` and :meth:`replace`, which edit the parameters, the
    attributes and the Adam moments together so they stay aligned.

    Args:
        params: trainable tensors by name, e.g. ``means`` [N, 3], ``quats`` [N, 4],
            ``scales`` [N, 3] (log), ``opacities`` [N, 1] (logit), ``sh_dc`` [N, 1, 3],
            ``sh_rest`` [N, K-1, 3].
        attrs: per-Gaussian non-trainable tensors, e.g. ``binding`` [N] (parent face).
    """

    def __init__(self, params: dict[str, Tensor], attrs: dict[str, Tensor] | None = None):
        super().__init__()
        self.params = nn.ParameterDict({k: nn.Parameter(v.detach().clone()) for k, v in params.items()})
        self.attrs: dict[str, Tensor] = {k: v.detach().clone() for k, v in (attrs or {}).items()}
        sizes = {k: v.shape[0] for k, v in [*self.params.items(), *self.attrs.items()]}
        if len(set(sizes.values())) > 1:
            raise ValueError(f"per-Gaussian tensors disagree on N: {sizes}")
        self.optimizer: torch.optim.Adam | None = None

    def _apply(self, fn, recurse=True):
        """``.to(device)`` and the like move the attributes with the parameters."""
        super()._apply(fn, recurse)
        self.attrs = {k: fn(v) for k, v in self.attrs.items()}
        return self

    def __len__(self) -> int:
        return next(iter(self.params.values())).shape[0]

    def __getitem__(self, name: str) -> Tensor:
        return self.params[name] if name in self.params else self.attrs[name]

    def make_optimizer(self, lrs: dict[str, float], eps: float = 1e-15) -> torch.optim.Adam:
        """One Adam parameter group per tensor, named, so its lr and state can be found."""
        missing = sorted(set(self.params) - set(lrs))
        if missing:
            raise ValueError(f"no learning rate for Gaussian parameter(s) {missing}")
        groups = [{"params": [p], "lr": lrs[k], "name": k} for k, p in self.params.items()]
        self.optimizer = fused_adam(groups, eps=eps)
        return self.optimizer

    def _swap(self, name: str, value: Tensor, moments) -> None:
        """Replaces parameter ``name`` by ``value``; ``moments(old) -> new`` maps its Adam moments."""
        old = self.params[name]
        new = nn.Parameter(value)
        if self.optimizer is not None:
            group = next(g for g in self.optimizer.param_groups if g["name"] == name)
            state = self.optimizer.state.pop(old, None)
            group["params"][0] = new
            if state:
                for key in ("exp_avg", "exp_avg_sq"):
                    state[key] = moments(state[key])
                self.optimizer.state[new] = state
        self.params[name] = new

    def extend(self, new: dict[str, Tensor]) -> None:
        """Adds Gaussians; ``new`` holds every parameter and attribute. Their Adam moments start at 0.

        Args:
            new: per-Gaussian tensors of M newcomers, by name. [M, ...]
        """
        expected = set(self.params) | set(self.attrs)
        if set(new) != expected:
            raise ValueError(f"extend needs {sorted(expected)}, got {sorted(new)}")
        for name, old in list(self.params.items()):
            extra = new[name].to(old)
            pad = lambda m, e=extra: torch.cat([m, torch.zeros_like(e)], 0)  # noqa: E731
            self._swap(name, torch.cat([old.detach(), extra], 0), pad)
        self.attrs = {k: torch.cat([v, new[k].to(v)], 0) for k, v in self.attrs.items()}

    def keep(self, mask: Tensor) -> None:
        """Keeps the Gaussians where ``mask`` is true, in order. [N] bool"""
        for name, old in list(self.params.items()):
            self._swap(name, old.detach()[mask], lambda m: m[mask])
        self.attrs = {k: v[mask] for k, v in self.attrs.items()}

    def reset(self, name: str, value: Tensor) -> None:
        """Overwrites parameter ``name`` (e.g. the opacity reset) and zeroes its moments."""
        self._swap(name, value.detach().clone(), torch.zeros_like)

    def tensors(self) -> dict[str, Tensor]:
        """Every per-Gaussian tensor, detached, by name (parameters and attributes)."""
        return {**{k: v.detach() for k, v in self.params.items()}, **self.attrs}

    def set_lr(self, name: str, lr: float) -> None:
        assert self.optimizer is not None
        next(g for g in self.optimizer.param_groups if g["name"] == name)["lr"] = lr
