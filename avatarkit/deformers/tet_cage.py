"""Gaussians embedded in the tetrahedra of a coarse cage around the body.

The cage's vertices are a vertex clustering of the canonical body (or every vertex of a
body that is already coarse, such as the learned ``cage`` body model), tetrahedralised with
scipy's Delaunay; tetrahedra with an edge much longer than the median (bridging the gap
between the legs or an arm and the torso) are dropped. Each cage vertex is posed by the
body: with ``drive=lbs`` by skinning with its nearest body vertex's weights, with
``drive=vertices`` by following that vertex directly (for a learned cage, whose own
vertices move with training).

A Gaussian's canonical mean is expressed in barycentric coordinates of the tetrahedron
that contains it (the nearest one when it lies outside the kept ones, where the affine
map extrapolates). The tetrahedron's deformation gradient F = D_posed·D_canonical⁻¹
moves its mean and shape: μ = Σ b_i v_i, Σ = F·Σ_c·Fᵀ, rendered as a precomputed
covariance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import Delaunay, cKDTree
from torch import Tensor
from torch.nn import functional as F

from avatarkit.body_models.base import BodyModelOutput
from avatarkit.body_models.cage import cluster
from avatarkit.deformers.base import DEFORMERS
from avatarkit.deformers.lbs import LBS
from avatarkit.errors import AvatarkitError
from avatarkit.gaussians import CovarianceGaussians, Gaussians, GaussianSet
from avatarkit.rotations import quat_to_rotmat


def tetrahedralise(points: np.ndarray, max_edge_factor: float) -> np.ndarray:
    """Delaunay tetrahedra of ``points`` without those with an edge > factor × median edge
    and without slivers (volume < 1e-3 × the median), whose inverse edge matrix explodes. [T, 4]"""
    tets = Delaunay(points).simplices  # [T, 4]
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    edges = np.stack([np.linalg.norm(points[tets[:, a]] - points[tets[:, b]], axis=1) for a, b in pairs], 1)
    volume = np.abs(np.linalg.det(points[tets[:, 1:]] - points[tets[:, :1]]))
    keep = (edges.max(1) <= max_edge_factor * np.median(edges)) & (volume >= 1e-3 * np.median(volume))
    if not keep.any():
        raise AvatarkitError("deformer.max_edge_factor removes every tetrahedron of the cage; raise it")
    return tets[keep]


@DEFORMERS.register("tet_cage")
class TetCage(LBS):
    """Barycentric embedding of canonical Gaussians in a tetrahedral cage."""

    @dataclass(frozen=True)
    class Config(LBS.Config):
        cage_vertices: int = 400  # about this many cage vertices (bodies with fewer use all)
        max_edge_factor: float = 3.0
        drive: str = "lbs"  # lbs | vertices

    def prepare(self, shape: dict[str, Tensor]) -> None:
        super().prepare(shape)
        if self.cfg.drive not in ("lbs", "vertices"):
            raise AvatarkitError(f"deformer.drive must be 'lbs' or 'vertices', got {self.cfg.drive!r}")
        device = self.canon_vertices.device
        body = self.canon_vertices.double().cpu().numpy()
        if len(body) > self.cfg.cage_vertices:
            ids, _ = cluster(body, self.body.faces.cpu().numpy(), self.cfg.cage_vertices)
            counts = np.bincount(ids)
            cage = np.zeros((len(counts), 3))
            np.add.at(cage, ids, body)
            cage /= counts[:, None]
        else:
            cage = body
        _, nearest = cKDTree(body).query(cage)  # body vertex that drives each cage vertex
        self.register_buffer("cage_source", torch.as_tensor(nearest, dtype=torch.long, device=device), persistent=False)
        self.register_buffer("cage_rest", torch.as_tensor(cage, dtype=torch.float32, device=device), persistent=False)
        tets = tetrahedralise(cage, self.cfg.max_edge_factor)
        self.register_buffer("tets", torch.as_tensor(tets, dtype=torch.long, device=device), persistent=False)
        centroids = cage[tets].mean(1)
        self.centroid_tree = cKDTree(centroids)
        self.cage_delaunay = Delaunay(cage)
        # Delaunay's simplex index → kept tetrahedron index (-1 where dropped).
        lookup = {tuple(sorted(t)): i for i, t in enumerate(tets.tolist())}
        self.simplex_to_tet = np.array([lookup.get(tuple(sorted(t)), -1) for t in self.cage_delaunay.simplices.tolist()])

    def containing(self, x: Tensor) -> Tensor:
        """The kept tetrahedron containing each point, else the one with the nearest centroid. [N]"""
        pts = x.detach().double().cpu().numpy()
        # scipy's walk starts where the previous point ended, so a point on a shared face can
        # land in either neighbour depending on its predecessor: query in a canonical order.
        order = np.lexsort(pts.T)
        found = np.empty(len(pts), dtype=np.int64)
        found[order] = self.cage_delaunay.find_simplex(pts[order])
        tet = np.where(found >= 0, self.simplex_to_tet[np.maximum(found, 0)], -1)
        outside = tet < 0
        if outside.any():
            tet[outside] = self.centroid_tree.query(pts[outside])[1]
        return torch.as_tensor(tet, dtype=torch.long, device=x.device)

    def posed_cage(self, posed) -> Tensor:
        """Cage vertices in the frame's pose. [Vc, 3]"""
        if self.cfg.drive == "vertices":
            return posed.vertices[0][self.cage_source]
        T = self.transforms(posed)
        W = self.body.lbs_weights[self.cage_source].to(T.dtype)  # [Vc, J]
        M = (W @ T[: W.shape[1], :3, :].reshape(W.shape[1], 12)).view(-1, 3, 4)
        return (M[..., :3] @ self.cage_rest[..., None].to(T.dtype))[..., 0] + M[..., 3]

    def anchors(self, gaussians: GaussianSet) -> Tensor:
        return self.cage_source[self.tets[self.containing(gaussians["means"]), 0]]

    def forward(self, gaussians: GaussianSet, posed: BodyModelOutput) -> Gaussians:
        x = gaussians["means"]
        tet = self.tets[self.containing(x)]  # [N, 4]
        rest = self.cage_rest.to(x.dtype)[tet]  # [N, 4, 3]
        moved = self.posed_cage(posed).to(x.dtype)[tet]  # [N, 4, 3]
        D_rest = (rest[:, 1:] - rest[:, :1]).transpose(1, 2)  # edge matrices [N, 3, 3]
        D_posed = (moved[:, 1:] - moved[:, :1]).transpose(1, 2)
        Fm = D_posed @ torch.linalg.inv(D_rest)  # deformation gradient [N, 3, 3]
        means = (Fm @ (x - rest[:, 0])[..., None])[..., 0] + moved[:, 0]
        frames = Fm @ quat_to_rotmat(F.normalize(gaussians["quats"], dim=-1))
        scales = gaussians["scales"].exp()
        covars = frames @ torch.diag_embed(scales**2) @ frames.transpose(1, 2)
        sh = torch.cat([gaussians["sh_dc"], gaussians["sh_rest"]], dim=1)
        return CovarianceGaussians(means=means, covars=covars, opacities=torch.sigmoid(gaussians["opacities"]).squeeze(-1), sh=sh,
                         sh_frames=frames if self.cfg.sh_in_frame else None)  # fmt: skip
