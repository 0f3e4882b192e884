"""The deformer of docs/architecture.md's worked example, as the page shows it.

Not imported at collection: tests/test_example_deformer.py runs it against a copy of the
registry, so no other test sees the extra entry."""

# --- docs/architecture.md: example begins ---
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from avatarkit.body_models import BodyModelOutput
from avatarkit.deformers import DEFORMERS, Deformer
from avatarkit.gaussians import Gaussians, GaussianSet, QuatScaleGaussians, inverse_sigmoid
from avatarkit.rotations import quat_multiply, rotmat_to_quat


@DEFORMERS.register("vertex_skinning")
class VertexSkinning(Deformer):
    """One Gaussian per body vertex: an offset in rest space, skinned with the vertex's weights."""

    @dataclass(frozen=True)
    class Config:
        init_scale: float = 0.01
        init_opacity: float = 0.1

    def initial(self, rest: BodyModelOutput, sh_degree: int) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        n = rest.vertices.shape[1]
        params = {"means": torch.zeros(n, 3), "quats": torch.tensor([1.0, 0, 0, 0]).repeat(n, 1),
                  "scales": torch.full((n, 3), math.log(self.cfg.init_scale)),
                  "opacities": inverse_sigmoid(torch.full((n, 1), self.cfg.init_opacity)),
                  "sh_dc": torch.zeros(n, 1, 3), "sh_rest": torch.zeros(n, (sh_degree + 1) ** 2 - 1, 3)}  # fmt: skip
        return params, {"vertex": torch.arange(n)}  # densifiers copy attributes to the children

    def forward(self, gaussians: GaussianSet, posed: BodyModelOutput) -> Gaussians:
        v = gaussians["vertex"]  # [N]
        A = torch.einsum("nj,jxy->nxy", self.body.lbs_weights[v], posed.joint_transforms[0])  # [N, 4, 4]
        rest = posed.v_shaped[0, v] + gaussians["means"]  # [N, 3]
        return QuatScaleGaussians(means=(A[:, :3, :3] @ rest[..., None])[..., 0] + A[:, :3, 3],  # [N, 3]
                         quats=quat_multiply(rotmat_to_quat(A[:, :3, :3]), gaussians["quats"]),  # [N, 4]
                         scales=gaussians["scales"].exp(), opacities=torch.sigmoid(gaussians["opacities"])[:, 0],
                         sh=torch.cat([gaussians["sh_dc"], gaussians["sh_rest"]], dim=1))  # fmt: skip

    def anchors(self, gaussians: GaussianSet) -> Tensor:
        return gaussians["vertex"]
# --- docs/architecture.md: example ends ---
