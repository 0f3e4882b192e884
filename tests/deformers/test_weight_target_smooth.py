"""HUGS's LBS weight target on bodies whose skinning weights vary smoothly.

On the procedural body the weights take a few dozen distinct rows, so every neighbour that
passes HUGS's confidence gate has exactly the nearest one's weights and the blend's
distance weighting never shows. Here every vertex has its own weights (a softmax of negative
distances to a few joint positions), so the blend decides the target.

HUGS ``hugs/models/hugs_wo_trimlp.py::smpl_lbsweight_top_k``, written out below in numpy:
the K = 6 nearest body vertices by distance d; neighbour k counts when
exp(−Σ_j |w_kj − w_0j| / (2·0.1²)) > 0.9, w_0 the nearest's weights; counted neighbours are
blended by exp(−d²) (``knn_points`` returns squared distances, HUGS takes exp(−dists)),
normalised to sum 1.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree

from avatarkit.body_models import build as build_body
from avatarkit.body_models.files import write_smpl
from avatarkit.deformers import DEFORMERS
from avatarkit.deformers import skinning_weights as sw
from avatarkit.gaussians import GaussianSet
from builders import compose_group

K = 6


def smooth_weights(vertices, joints, tau):
    """softmax_j(−‖v − joint_j‖ / tau): distinct, smoothly varying weights per vertex. [V, J]"""
    logits = -np.linalg.norm(vertices[:, None, :] - joints[None], axis=-1) / tau
    e = np.exp(logits - logits.max(1, keepdims=True))
    return e / e.sum(1, keepdims=True)


def hugs_target(vertices, weights, x, k=K, blend="squared"):
    """smpl_lbsweight_top_k, transcribed in float64 numpy with brute-force neighbours.
    ``blend``: "squared" (HUGS), or "linear" (exp(−d), for the sensitivity checks). [N, J]"""
    out = np.empty((len(x), weights.shape[1]))
    for n, point in enumerate(x):
        dist = np.sqrt(((vertices - point) ** 2).sum(-1))
        nearest = np.argsort(dist, kind="stable")[:k]
        w = weights[nearest]  # [k, J]
        conf = np.array([math.exp(-np.abs(w[i] - w[0]).sum() / (2 * 0.1**2)) > 0.9 for i in range(k)])
        d = dist[nearest]
        b = np.exp(-(d**2)) if blend == "squared" else np.exp(-d)
        b = b * conf
        out[n] = (b / b.sum()) @ w
    return out


def gate_counts(vertices, weights, x, k=K):
    """Per query: how many of its k nearest pass the gate, and whether their weights differ."""
    counts, distinct = [], []
    for point in x:
        nearest = np.argsort(((vertices - point) ** 2).sum(-1), kind="stable")[:k]
        w = weights[nearest]
        conf = np.exp(-np.abs(w - w[0]).sum(-1) / 0.02) > 0.9
        counts.append(int(conf.sum()))
        distinct.append(len(np.unique(w[conf].round(14), axis=0)) == conf.sum())
    return np.array(counts), np.array(distinct)


def grid_body(seed=0):
    """A jittered 10×10×5 grid of 0.15 m, 4 joints, weights at tau 40 m: near-uniform but distinct,
    neighbours' weight L1 distances straddling the gate's 0.0021."""
    rng = np.random.default_rng(seed)
    cells = np.stack(np.meshgrid(np.arange(10), np.arange(10), np.arange(5), indexing="ij"), -1).reshape(-1, 3)
    vertices = cells * 0.15 + 0.03 * rng.standard_normal(cells.shape)
    joints = np.array([[0.0, 0.0, 0.0], [1.4, 0.2, 0.3], [0.3, 1.3, 0.6], [1.2, 1.2, 0.0]])
    weights = smooth_weights(vertices, joints, tau=40.0)
    x = vertices[rng.integers(len(vertices), size=300)] + 0.05 * rng.standard_normal((300, 3))
    return vertices, weights, x


def test_target_blends_the_gated_neighbours_by_exp_of_minus_squared_distance():
    vertices, weights, x = grid_body()
    counts, distinct = gate_counts(vertices, weights, x)
    # the fixture exercises the blend and the gate: several distinct confident neighbours, some rejected
    assert len(np.unique(weights.round(14), axis=0)) == len(weights)
    assert (counts >= 2).mean() > 0.9 and distinct.all()
    assert (counts < K).mean() > 0.5
    ref = hugs_target(vertices, weights, x)
    ours = sw.topk_weights(cKDTree(vertices), torch.from_numpy(weights), torch.from_numpy(x), K)
    assert ours.dtype == torch.float64
    np.testing.assert_allclose(ours.numpy(), ref, rtol=0, atol=1e-12)
    # tolerance vs what a wrong blend or no blend would be off by on this body
    assert np.abs(hugs_target(vertices, weights, x, blend="linear") - ref).max() > 1e-6
    assert np.abs(weights[cKDTree(vertices).query(x)[1]] - ref).max() > 1e-5


def smooth_smpl(tmp_path, tau=4.0):
    """The procedural SMPL body with its weights replaced by smooth ones about its joints."""
    path = write_smpl(tmp_path / "SMPL_NEUTRAL.npz", fmt="npz")
    data = dict(np.load(path, allow_pickle=True))
    v = data["v_template"]
    data["weights"] = smooth_weights(v, data["J_regressor"] @ v, tau)
    np.savez(path, **data)
    return build_body("smpl", model_path=str(path))


def test_hugs_deformer_weight_loss_targets_the_official_blend_on_a_smooth_body(tmp_path, monkeypatch):
    body = smooth_smpl(tmp_path)
    small = ["init_count=0", "weights.resolution=16", "weights.channels=4", "weights.prefit_steps=2"]
    cfg = compose_group("deformer", "hugs", [f"deformer.{s}" for s in small])
    assert cfg["lbs_knn"] == K and cfg["lbs_loss"] > 0
    deformer = DEFORMERS.build(cfg, body=body)
    deformer.prepare({"betas": torch.zeros(1, 10)})
    params, attrs = deformer.initial(None, sh_degree=0)
    g = torch.Generator().manual_seed(1)
    params["means"] = params["means"] + 0.01 * torch.randn(params["means"].shape, generator=g)  # off the vertices
    gs = GaussianSet(params, attrs)
    with torch.no_grad():  # the heads decode a small constant offset: the target is read there
        deformer.geometry.offset.weight.zero_()
        deformer.geometry.offset.bias.copy_(torch.tensor([3e-3, -2e-3, 1e-3], device="cpu"))
    targets = []
    topk = sw.topk_weights

    def recording(*args, **kwargs):
        targets.append(topk(*args, **kwargs))
        return targets[-1]

    monkeypatch.setattr(sw, "topk_weights", recording)
    deformer.regularisers(gs, None, torch.ones(len(gs), dtype=torch.bool))
    assert len(targets) == 1
    verts = deformer.canon_vertices.double().numpy()  # the subject's body in HUGS's star pose
    weights = body.lbs_weights.float().double().numpy()  # the deformer blends float32 weights
    # HUGS reads the target at the decoded position x + offset (its gs_xyz), the weights at x
    x = deformer.canonical(gs).means.detach().double().numpy()
    np.testing.assert_allclose(x - gs["means"].detach().double().numpy(), [[3e-3, -2e-3, 1e-3]] * len(x), atol=1e-6)
    sample = np.arange(0, len(x), 7)  # a few hundred Gaussians keep the brute force fast
    counts, distinct = gate_counts(verts, weights, x[sample])
    assert (counts >= 2).mean() > 0.5 and distinct.mean() > 0.8  # the mesh repeats a few vertices
    ref = hugs_target(verts, weights, x[sample])
    got = targets[0].detach().double().numpy()[sample]
    # float32 blending: ~1e-8 off here; an exp(−d) blend is off by ~2e-6
    np.testing.assert_allclose(got, ref, rtol=0, atol=2e-7)
    assert np.abs(hugs_target(verts, weights, x[sample], blend="linear") - ref).max() > 2e-6
