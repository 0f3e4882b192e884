"""GaussianAvatars' densifier: 3DGS ADC whose children inherit their parent's face, and
which never removes the last Gaussian of a face."""

from __future__ import annotations

import torch
from torch import Tensor

from avatarkit.densifiers.adc import ADC
from avatarkit.densifiers.base import DENSIFIERS
from avatarkit.errors import AvatarkitError


@DENSIFIERS.register("binding_aware")
class BindingAware(ADC):
    # Children copy every attribute of their parent, the binding included (see ADC).

    def protect(self, gaussians, drop: Tensor) -> Tensor:
        if "binding" not in gaussians.attrs:
            raise AvatarkitError("densifier 'binding_aware' needs Gaussians bound to faces (deformer=triangle_binding)")
        binding = gaussians["binding"]  # [N]
        faces = int(binding.max()) + 1
        left = torch.bincount(binding[~drop], minlength=faces)  # [F]
        orphaned = left[binding] == 0  # [N]: its face would lose every Gaussian
        return drop & ~orphaned
