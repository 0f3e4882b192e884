"""GART's k-NN smoothness statistic: the sample std of attributes over each Gaussian's neighbours.

``values[idx].std(1)`` computes the same, but PyTorch's CPU ``std`` over a middle dimension
of size K and the backward of advanced indexing (``index_put_`` with accumulate) cost about
100 ms a call at 18k Gaussians. Here the neighbours are gathered neighbour-major, [K, N, C],
so the reductions over K are K − 1 elementwise adds, and the backward is one ``index_add_``.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable


class NeighbourStd(torch.autograd.Function):
    """Per-row sample std (Bessel-corrected, as ``Tensor.std``) over the rows ``idx`` names.

    Where a std is zero its gradient is zero, as PyTorch's ``std`` backward sets it.
    """

    @staticmethod
    def forward(ctx, values: Tensor, idx: Tensor) -> Tensor:
        """values [N, C], idx [M, K] (rows of values, K ≥ 2) → std [M, C]"""
        K = idx.shape[1]
        flat = idx.T.reshape(-1)  # [K·M], neighbour-major
        gathered = values.index_select(0, flat).view(K, idx.shape[0], values.shape[1])  # [K, M, C]
        dev = gathered - gathered.mean(0)  # [K, M, C]
        std = dev.square().sum(0).div_(K - 1).sqrt_()  # [M, C]
        ctx.save_for_backward(flat, dev, std)
        ctx.rows = values.shape[0]
        return std

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:
        flat, dev, std = ctx.saved_tensors
        K = dev.shape[0]
        # d std / d x_k = (x_k − mean) / ((K − 1)·std); the mean's own term sums to zero over k.
        scale = (grad / (std * (K - 1))).masked_fill_(std == 0, 0)  # [M, C]
        contrib = (dev * scale).view(-1, dev.shape[2])  # [K·M, C]
        out = torch.zeros(ctx.rows, dev.shape[2], dtype=dev.dtype, device=dev.device)
        return out.index_add_(0, flat, contrib), None


def neighbour_std(values: Tensor, idx: Tensor) -> Tensor:
    """The sample std of ``values`` [N, C] over each row of neighbours ``idx`` [M, K]. [M, C]"""
    return NeighbourStd.apply(values, idx)
