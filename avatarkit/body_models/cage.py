"""A learned coarse cage around a source body model.

The cage is a low-resolution mesh made by vertex clustering of the source's rest mesh:
each cage vertex is the mean of the source vertices in one grid cell, so it follows the
source's shape (and expression) blendshapes exactly, and its skinning weights are the
cluster's mean source weights. It is posed with the source's joint transforms.

This is the one body model with a trainable parameter: per-vertex ``offsets`` added to the
cage's rest shape. A coarse cage cannot hug every subject (hair, loose clothing, a
shape the source's blendshapes miss), so the avatar optimisation moves the cage vertices
where its Gaussians need them while skinning stays the source body's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import torch
from torch import Tensor, nn

from avatarkit.body_models.base import BODY_MODELS, BodyModel, BodyModelOutput
from avatarkit.body_models.lbs import skin
from avatarkit.errors import AvatarkitError


def cluster(vertices: np.ndarray, faces: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering on a uniform grid whose cell size gives about ``target`` clusters.

    Args:
        vertices: rest mesh. [V, 3]
        faces: its triangles. [F, 3]
        target: wanted number of cage vertices.

    Returns:
        Cluster id of every source vertex [V] and the cage triangles [Fc, 3].
    """
    lo, hi = vertices.min(0), vertices.max(0)
    small, large = 1e-4 * np.linalg.norm(hi - lo), np.linalg.norm(hi - lo)
    for _ in range(40):  # bisection on the cell size (cluster count falls as cells grow)
        cell = np.sqrt(small * large)
        keys = np.floor((vertices - lo) / cell).astype(np.int64)
        _, ids = np.unique(keys, axis=0, return_inverse=True)
        count = ids.max() + 1
        small, large = (cell, large) if count > target else (small, cell)
    tri = ids.reshape(-1)[faces]  # [F, 3]
    keep = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    tri = tri[keep]
    _, first = np.unique(np.sort(tri, 1), axis=0, return_index=True)
    return ids.reshape(-1), tri[np.sort(first)]


@BODY_MODELS.register("cage")
class Cage(BodyModel):
    """A coarse, skinned cage of a source body model with learned rest offsets."""

    @dataclass(frozen=True)
    class Config:
        """Args:
        source: the body model the cage wraps (``flame``, ``smpl``, ``anny``).
        model_path: the source's model file.
        num_vertices: about how many cage vertices to make.
        source_options: further ``Config`` fields of the source.
        """

        source: str = "flame"
        model_path: str = ""
        num_vertices: int = 512
        source_options: Mapping[str, Any] = field(default_factory=dict)

    def __init__(self, cfg: "Cage.Config"):
        super().__init__()
        if cfg.source == "cage":
            raise AvatarkitError("cage: the source must be a body model other than 'cage'")
        options = dict(cfg.source_options)
        if cfg.model_path:
            options["model_path"] = cfg.model_path
        self.source = BODY_MODELS.build({"name": cfg.source, **options})
        self.cfg = cfg
        self.joint_names = self.source.joint_names
        v = self.source.v_template.detach().double().cpu().numpy()
        ids, faces = cluster(v, self.source.faces.cpu().numpy(), cfg.num_vertices)
        self.register_buffer("cluster_ids", torch.as_tensor(ids, dtype=torch.long), persistent=False)  # [V]
        counts = torch.as_tensor(np.bincount(ids), dtype=torch.float32)
        self.register_buffer("cluster_counts", counts, persistent=False)  # [Vc]
        self.register_buffer("faces", torch.as_tensor(faces, dtype=torch.long), persistent=False)
        self.register_buffer("parents", self.source.parents.clone(), persistent=False)
        self.register_buffer("v_template", self.cluster_mean(self.source.v_template[None])[0], persistent=False)
        self.register_buffer("lbs_weights", self.cluster_mean(self.source.lbs_weights[None])[0], persistent=False)
        self.offsets = nn.Parameter(torch.zeros(len(counts), 3))  # learned rest-shape correction [Vc, 3]

    def cluster_mean(self, values: Tensor) -> Tensor:
        """Mean of per-source-vertex values over each cage vertex's cluster.

        Args:
            values: per source vertex. [B, V, C]

        Returns:
            Per cage vertex. [B, Vc, C]
        """
        out = values.new_zeros(values.shape[0], self.cluster_counts.shape[0], values.shape[2])
        return out.index_add(1, self.cluster_ids, values) / self.cluster_counts.to(values.dtype)[:, None]

    def forward(self, **inputs: Tensor) -> BodyModelOutput:
        """Poses the cage; takes the source's arguments (``betas``, poses, ``transl`` ...)."""
        body = self.source(**inputs)
        rest = self.cluster_mean(body.v_shaped) + self.offsets  # [B, Vc, 3]
        A = body.joint_transforms
        # The source's transforms include its translation; skinning the rest cage with them
        # places the cage where the body is.
        return BodyModelOutput(skin(rest, self.lbs_weights, A), body.joints, A, rest)
