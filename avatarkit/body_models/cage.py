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
from typing import Any, Mapping, Optional

import numpy as np
import torch
from torch import Tensor, nn

from avatarkit.body_models.base import BODY_MODELS, BodyModel, BodyModelOutput, BodyParameter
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


def majority(labels: Optional[Tensor], ids: np.ndarray, count: int) -> Optional[Tensor]:
    """The most common label of each cluster (the smallest on ties), None without labels.

    Args:
        labels: per source vertex, or None. [V]
        ids: cluster of every source vertex. [V]
        count: number of clusters.

    Returns:
        Per cluster. [count] long
    """
    if labels is None:
        return None
    votes = np.zeros((count, int(labels.max()) + 1), dtype=np.int64)
    np.add.at(votes, (ids, labels.cpu().numpy()), 1)
    return torch.as_tensor(votes.argmax(1), dtype=torch.long, device=labels.device)


@BODY_MODELS.register("cage")
class Cage(BodyModel):
    """A coarse, skinned cage of a source body model with learned rest offsets."""

    @dataclass(frozen=True)
    class Config:
        """Args:
        source: the body model the cage wraps (``flame``, ``smpl``, ``anny``); ``auto``
            is the dataset's kind (in a run).
        model_path: the source's model file.
        num_vertices: about how many cage vertices to make.
        source_options: further ``Config`` fields of the source.
        """

        source: str = "auto"
        model_path: Optional[str] = None
        num_vertices: int = 512
        source_options: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def for_dataset(cls, cfg: dict[str, Any], body_kind: str, model_path: Optional[str]) -> dict[str, Any]:
        """Resolves ``source: auto`` to the dataset's kind, then the source's own settings."""
        cfg = dict(cfg)
        if cfg.get("source", "auto") == "auto":
            cfg["source"] = body_kind
        if cfg["source"] == "cage":
            raise AvatarkitError("cage: the source must be a body model other than 'cage'")
        options = dict(cfg.get("source_options") or {})
        inner = {"name": cfg["source"], **options, "model_path": cfg.get("model_path") or options.get("model_path")}
        inner = BODY_MODELS.get(cfg["source"]).for_dataset(inner, body_kind, model_path)  # type: ignore[attr-defined]
        del inner["name"]
        cfg["model_path"] = inner.pop("model_path", None)
        cfg["source_options"] = inner
        return cfg

    def __init__(self, cfg: "Cage.Config"):
        super().__init__()
        if cfg.source == "cage":
            raise AvatarkitError("cage: the source must be a body model other than 'cage'")
        if cfg.source == "auto":
            raise AvatarkitError(
                "cage: source 'auto' is the dataset's body model, known in a run; name it here (flame, smpl, anny)"
            )
        options = dict(cfg.source_options)
        if cfg.model_path:
            options["model_path"] = cfg.model_path
        self.source = BODY_MODELS.build({"name": cfg.source, **options})
        self.cfg = cfg
        self.joint_names = self.source.joint_names
        v = self.source.v_template.detach().double().cpu().numpy()
        ids, faces = cluster(v, self.source.faces.cpu().numpy(), cfg.num_vertices)
        self.register_buffer("cluster_ids", torch.as_tensor(ids, dtype=torch.long), persistent=False)  # [V]; cpu: load-time buffer, moved by .to(device)
        counts = torch.as_tensor(np.bincount(ids), dtype=torch.float32)  # cpu: load-time buffer, moved by .to(device)
        self.register_buffer("cluster_counts", counts, persistent=False)  # [Vc]
        self.register_buffer("faces", torch.as_tensor(faces, dtype=torch.long), persistent=False)  # cpu: load-time buffer, moved by .to(device)
        self.register_buffer("parents", self.source.parents.clone(), persistent=False)
        self.register_buffer("v_template", self.cluster_mean(self.source.v_template[None])[0], persistent=False)
        self.register_buffer("lbs_weights", self.cluster_mean(self.source.lbs_weights[None])[0], persistent=False)
        self.register_buffer("vertex_regions", majority(self.source.vertex_regions, ids, len(counts)), persistent=False)
        self.offsets = nn.Parameter(torch.zeros(len(counts), 3))  # learned rest-shape correction [Vc, 3]; cpu: load-time parameter, moved by .to(device)

    def cluster_mean(self, values: Tensor) -> Tensor:
        """Mean of per-source-vertex values over each cage vertex's cluster.

        Args:
            values: per source vertex. [B, V, C]

        Returns:
            Per cage vertex. [B, Vc, C]
        """
        out = values.new_zeros(values.shape[0], self.cluster_counts.shape[0], values.shape[2])
        return out.index_add(1, self.cluster_ids, values) / self.cluster_counts.to(values.dtype)[:, None]

    def parameters_spec(self) -> tuple[BodyParameter, ...]:
        return self.source.parameters_spec()

    def forward(self, **inputs: Tensor) -> BodyModelOutput:
        """Poses the cage; takes the source's arguments (:meth:`parameters_spec`)."""
        body = self.source(**inputs)
        rest = self.cluster_mean(body.v_shaped) + self.offsets  # [B, Vc, 3]
        A = body.joint_transforms
        # The source's transforms include its translation; skinning the rest cage with them
        # places the cage where the body is.
        return BodyModelOutput(skin(rest, self.lbs_weights, A), body.joints, A, rest)
