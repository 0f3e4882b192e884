"""HUGS's triplane heads (``deformer=hugs``, avatarkit/deformers/trimlp.py) against the official
``hugs_trimlp.py`` / ``decoders.py`` / ``init_opt.py``: the sizes and rates, the decode and the
skinning written out, the split rule on the stored multiplier, the fit before training, and a
resume that keeps the fitted heads."""

from __future__ import annotations

import math
import os
import signal

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from avatarkit.avatar import checkpoint
from avatarkit.avatar.run import load_run
from avatarkit.body_models import build as build_body
from avatarkit.body_models.files import write_smpl
from avatarkit.deformers import DEFORMERS
from avatarkit.densifiers import DENSIFIERS, Schedule, StepContext
from avatarkit.densifiers.ops import sample_in
from avatarkit.engine.trainer import Trainer
from avatarkit.errors import AvatarkitError
from avatarkit.gaussians import GaussianSet
from avatarkit.rotations import quat_to_rotmat, rotmat_to_quat
from builders import compose_group, compose_run, fast

SMALL = ["init_count=0", "weights.resolution=16", "weights.channels=4", "prefit_steps=0"]


@pytest.fixture(scope="module")
def body(tmp_path_factory):
    path = write_smpl(tmp_path_factory.mktemp("smpl") / "SMPL_NEUTRAL.npz", fmt="npz")
    return build_body("smpl", model_path=str(path))


def trimlp(body, *small: str, sh_degree: int = 1):
    """The HUGS deformer preset, prepared, and its initial set."""
    cfg = compose_group("deformer", "hugs", [f"deformer.{s}" for s in (*SMALL, *small)])
    d = DEFORMERS.build(cfg, body=body)
    d.prepare({"betas": torch.zeros(1, 10, device="cpu")})
    params, attrs = d.initial(None, sh_degree=sh_degree)
    return d, GaussianSet(params, attrs)


def test_the_heads_have_the_official_sizes_and_rates(body):
    cfg = compose_group("deformer", "hugs", ["deformer.init_count=0"])
    assert cfg["name"] == "trimlp" and cfg["prefit_steps"] == 7000 and cfg["shape_output"] == "quaternion"
    d = DEFORMERS.build(cfg, body=body)
    d.prepare({"betas": torch.zeros(1, 10, device="cpu")})
    assert d.weight_source.planes.shape == (3, 32, 256, 256)  # TriPlane(32, 256): three randn planes
    linear = lambda m: [(x.in_features, x.out_features) for x in m.modules() if isinstance(x, torch.nn.Linear)]  # noqa: E731
    assert linear(d.geometry.trunk) == [(96, 128), (128, 128)]  # GeometryDecoder: 3·32 → 128 → 128, GELU
    assert [linear(h)[0] for h in (d.geometry.offset, d.geometry.rotation, d.geometry.scale)] == [
        (128, 3), (128, 6), (128, 3)]  # fmt: skip
    assert linear(d.appearance.trunk) == [(96, 64), (64, 64)]  # AppearanceDecoder: hidden 64
    assert linear(d.appearance.opacity)[0] == (64, 1) and linear(d.appearance.sh)[0] == (64, 48)  # 16·3 SH
    rates = d.learning_rates  # cfg.human.lr: vembed, geometry, appearance 1e-3; deformation 1e-4
    assert (rates["weight_source.planes"], rates["geometry"], rates["appearance"]) == (1e-3, 1e-3, 1e-3)
    assert rates["weight_source.decoder"] == 1e-4
    assert d.prefit_rates["weight_source.decoder"] == 5e-4  # optimize_init: deformation 5e-4, the rest 1e-3
    params, attrs = d.initial(None, sh_degree=0)
    assert set(params) == {"means"} and set(attrs) == {"scale_multiplier"}  # _xyz and scaling_multiplier only
    assert torch.equal(attrs["scale_multiplier"], torch.ones(len(params["means"]), 1, device="cpu"))


def plane_features(planes, u):
    """HUGS's TriPlane.forward at normalised points u [N, 3] in [-1, 1]: xy, xz, yz. [N, 3C]"""
    feats = []
    for k, (a, b) in enumerate([(0, 1), (0, 2), (1, 2)]):
        grid = u[:, [a, b]].reshape(1, -1, 1, 2)
        f = F.grid_sample(planes[k : k + 1], grid, mode="bilinear", padding_mode="border", align_corners=True)
        feats.append(f[0, :, :, 0].T)
    return torch.cat(feats, 1)


def linear_layers(module):
    return [m for m in module.modules() if isinstance(m, torch.nn.Linear)]


def two_gelu(layers, f):
    (a, b) = layers
    return F.gelu(F.gelu(f @ a.weight.T + a.bias) @ b.weight.T + b.bias)


def gram_schmidt(d6):
    """PyTorch3D's rotation_6d_to_matrix, as HUGS calls it: rows b1, b2, b1 × b2."""
    b1 = d6[:, :3] / d6[:, :3].norm(dim=-1, keepdim=True)
    a2 = d6[:, 3:]
    b2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = b2 / b2.norm(dim=-1, keepdim=True)
    return torch.stack([b1, b2, torch.linalg.cross(b1, b2)], 1)


def test_forward_skins_the_decoded_gaussians_as_hugs(body):
    d, gs = trimlp(body, sh_degree=1)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        gs.attrs["scale_multiplier"] = 0.5 + torch.rand(len(gs), 1, generator=gen, device="cpu")
        for p in d.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=gen, device="cpu"))
    pose = 0.3 * torch.randn(1, 69, generator=gen, device="cpu")
    posed = body(betas=torch.zeros(1, 10, device="cpu"), body_pose=pose,
                 global_orient=0.2 * torch.randn(1, 3, generator=gen, device="cpu"),
                 transl=torch.tensor([[0.1, -0.2, 0.3]], device="cpu"))  # fmt: skip
    with torch.no_grad():
        out = d(gs, posed)
        x = gs["means"]
        f = plane_features(d.weight_source.planes, d.weight_source.bounds.normalise(x))
        h = two_gelu(linear_layers(d.geometry.trunk), f)
        g = d.geometry
        offset, rot6d = h @ g.offset.weight.T + g.offset.bias, h @ g.rotation.weight.T + g.rotation.bias
        scale = F.gelu(h @ g.scale.weight.T + g.scale.bias) * gs["scale_multiplier"]
        a = two_gelu(linear_layers(d.appearance.trunk), f)
        opacity = torch.sigmoid(a @ d.appearance.opacity.weight.T + d.appearance.opacity.bias)[:, 0]
        sh = (a @ d.appearance.sh.weight.T + d.appearance.sh.bias).view(-1, 16, 3)[:, :4]  # degree 1
        W = torch.softmax(d.weight_source.decoder(f) / 0.1, -1)  # F.softmax(lbs_weights / 0.1)
        # lbs_extra: T = Σ w_j A_j (A_canonical,j)⁻¹ applied to x + offset; frame = T₃ₓ₃ · R(rot6d)
        T = torch.einsum("nj,jab->nab", W, posed.joint_transforms[0] @ d.canon_inverse)
        means = (T[:, :3, :3] @ (x + offset)[..., None])[..., 0] + T[:, :3, 3]
        # deformed_gs_rotq = matrix_to_quaternion(lbs_T[:, :3, :3] @ gs_rotmat): the blended, not
        # orthonormal, frame made a quaternion
        frame = quat_to_rotmat(F.normalize(rotmat_to_quat(T[:, :3, :3] @ gram_schmidt(rot6d)), dim=-1))
        got = quat_to_rotmat(F.normalize(out.quats, dim=-1))
    np.testing.assert_allclose(out.means.numpy(), means.numpy(), atol=2e-5)
    np.testing.assert_allclose(got.numpy(), frame.numpy(), atol=2e-5)
    np.testing.assert_allclose(out.scales.numpy(), scale.abs().numpy(), atol=1e-6)  # s² renders; |s| kept
    np.testing.assert_allclose(out.opacities.numpy(), opacity.numpy(), atol=1e-6)
    np.testing.assert_allclose(out.sh.numpy(), sh.numpy(), atol=1e-6)


def test_splits_sample_the_decoded_shape_and_divide_the_multiplier(body):
    d, gs = trimlp(body)
    with torch.no_grad():  # elongated decoded scales (GELU(1) : GELU(0.2) ≈ 7 ≥ HUGS's 2), opaque
        d.geometry.scale.weight.zero_()
        d.geometry.scale.bias.copy_(torch.tensor([1.0, 0.2, 0.2], device="cpu"))
        d.appearance.opacity.bias.fill_(5.0)
    gs.make_optimizer({"means": 1e-3})
    n = len(gs)
    hot = torch.zeros(n, dtype=torch.bool, device="cpu")
    hot[::3] = True
    m2d = torch.zeros(1, n, 2, requires_grad=True, device="cpu")
    m2d.grad = hot[None, :, None].float().expand(1, n, 2).clone()
    radii = torch.ones(1, n, 2, dtype=torch.int32, device="cpu")
    world = torch.full((n, 3), 0.5, device="cpu")  # above percent_dense × 1 m: split, not clone
    schedule = Schedule(densify_from=1, densify_until=100, densify_every=1, opacity_reset_every=0, prune_big_after=10)
    ctx = StepContext(step=2, gaussians=gs, means2d=m2d, radii=radii, world_scales_of=lambda: world, width=64,
                      height=64, extent=1.0, schedule=schedule, deformer=d)  # fmt: skip
    parents = d.attributes(gs)
    densifier = DENSIFIERS.build(compose_group("densifier", "hugs"))
    torch.manual_seed(3)
    densifier.step_post_backward(ctx)
    assert set(gs.params) == {"means"} and set(gs.attrs) == {"scale_multiplier"}
    m = int(hot.sum())
    assert len(gs) == n - m + 2 * m  # HUGS's densify_and_split: the parents go, N = 2 children each
    kids = {k: v[hot].repeat(2, *[1] * (v.dim() - 1)) for k, v in parents.items()}
    torch.manual_seed(3)
    expected = sample_in(kids)  # x + R·(z ⊙ s) of the decoded rotation and scale, around the stored x
    np.testing.assert_allclose(gs["means"][n - m :].detach().numpy(), expected.numpy(), atol=1e-6)
    assert torch.equal(gs["means"][: n - m], parents["means"][~hot])
    # scaling_multiplier[selected].repeat(N, 1) / (0.8 · N)
    np.testing.assert_allclose(gs["scale_multiplier"][n - m :].numpy(), np.full((2 * m, 1), 1 / 1.6), rtol=1e-6)
    assert math.isclose(float(parents["scales"].exp().amax()), 0.8413447 * 1, rel_tol=1e-5)  # GELU(1)


def test_pruning_reads_the_decoded_opacity(body):
    d, gs = trimlp(body)
    with torch.no_grad():
        d.appearance.opacity.weight.zero_()
        d.appearance.opacity.bias.fill_(-8.0)  # σ(−8) < 0.005
    n = len(gs)
    gs.make_optimizer({"means": 1e-3})
    m2d = torch.zeros(1, n, 2, requires_grad=True, device="cpu")
    m2d.grad = torch.zeros(1, n, 2, device="cpu")
    schedule = Schedule(densify_from=1, densify_until=100, densify_every=1, opacity_reset_every=0, prune_big_after=10)
    ctx = StepContext(step=2, gaussians=gs, means2d=m2d, radii=torch.ones(1, n, 2, dtype=torch.int32, device="cpu"),
                      world_scales_of=lambda: torch.full((n, 3), 1e-3, device="cpu"), width=64, height=64, extent=1.0,
                      schedule=schedule, deformer=d)  # fmt: skip
    DENSIFIERS.build(compose_group("densifier", "hugs")).step_post_backward(ctx)
    assert len(gs) == 0  # opacity_tmp < min_opacity: all of them


def test_the_fit_before_training_reaches_the_initial_values(body):
    d, gs = trimlp(body)
    targets = {k: v.clone() for k, v in d._targets.items()}
    start = gs["means"].detach().clone()

    def errors():
        with torch.no_grad():
            out = d.decode(gs)
            f = d.features(gs["means"])
            offset, rot6d, scale = d.geometry(f)
            return {"offset": (out.means - gs["means"]).abs().mean(), "opacity": (out.opacities - 0.1).abs().mean(),
                    "scale": ((scale - targets["scales"]) / targets["scales"]).abs().mean(),
                    "rot6d": (rot6d - targets["rot6d"]).abs().mean(), "sh": (out.sh - targets["sh"][:, :4]).abs().mean(),
                    "weights": (d.weights(gs["means"]) - targets["weights"]).abs().mean()}  # fmt: skip

    before = errors()
    d.cfg = type(d.cfg)(**{**vars(d.cfg), "prefit_steps": 800})
    d.fit(gs, 0.5, lambda: False)  # 400 steps: a run half the official length
    after = errors()
    for name in before:
        assert after[name] < 0.3 * before[name], (name, float(before[name]), float(after[name]))
    assert float(after["opacity"]) < 0.02 and float(after["offset"]) < 0.01
    assert not torch.equal(gs["means"], start)  # the positions move with the planes, as HUGS's _xyz does
    assert not hasattr(d, "_targets")  # fitted once


def test_a_resumed_run_keeps_the_fitted_heads_and_their_sh_degree(tmp_path):
    cfg = compose_run(["method=hugs", *fast("hugs"), "train.iterations=3", "train.checkpoint_every=100",
                       "schedule.paper_iterations=3", "deformer.prefit_steps=5", "train.sh_degree=1"])  # fmt: skip
    first = Trainer(cfg, tmp_path)
    first.save()  # at step 0: the heads are fitted first
    first.train_step()
    first.save()
    heads = {k: v.detach().clone() for k, v in first.avatar.deformer.state_dict().items()}
    second = Trainer(cfg, tmp_path)
    calls = []
    second.avatar.deformer.prefit = lambda *a: calls.append(a)  # a resume must not fit again
    second.load_state(checkpoint.load(checkpoint.latest(tmp_path)))
    second.train_step()
    assert not calls and second.step == 2
    assert int(second.avatar.deformer.sh_count) == 4  # (1 + 1)²
    step0 = checkpoint.load(tmp_path / "checkpoints" / "step-0000000.pt")
    assert not torch.equal(step0["deformer"]["geometry.offset.weight"], heads["geometry.offset.weight"])  # trained
    fresh = Trainer(cfg, tmp_path / "fresh")
    assert not torch.equal(fresh.avatar.deformer.state_dict()["geometry.offset.weight"],
                           step0["deformer"]["geometry.offset.weight"])  # step 0 holds the fitted heads  fmt: skip


def test_a_stop_during_the_fit_saves_the_run_unfitted_and_its_resume_fits_it_again(tmp_path):
    """SIGTERM while the heads are fitted ends the fit at its next step, saves step 0 with the
    heads as they were before it, and exits 143; the resume fits from the start and ends where
    an uninterrupted run does. Eval and export refuse the unfitted checkpoint."""
    cfg = compose_run(["method=hugs", *fast("hugs"), "train.iterations=2", "train.checkpoint_every=100",
                       "schedule.paper_iterations=2", "deformer.prefit_steps=6"])  # fmt: skip
    whole = Trainer(cfg, tmp_path / "whole")
    whole.fit()
    run = tmp_path / "stopped"
    stopped = Trainer(cfg, run)
    deformer = stopped.avatar.deformer
    unfitted = {k: v.detach().clone() for k, v in deformer.state_dict().items()}
    features, calls = deformer.weight_source.features, []

    def signalling(x):  # a pre-emption arriving in the fit's third step
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGTERM)
        return features(x)

    deformer.weight_source.features = signalling
    with pytest.raises(SystemExit) as exit_:
        stopped.fit()
    assert exit_.value.code == 128 + signal.SIGTERM and len(calls) == 3
    saved = checkpoint.load(checkpoint.latest(run))
    assert saved["step"] == 0 and saved["fitted"] is False
    for key, value in unfitted.items():
        assert torch.equal(saved["deformer"][key], value), key
    with pytest.raises(AvatarkitError, match="stop request ended the deformer's fit"):
        load_run(run)
    resumed = Trainer(cfg, run)
    resumed.load_state(saved)
    resumed.fit()
    for key, value in whole.avatar.deformer.state_dict().items():
        torch.testing.assert_close(resumed.avatar.deformer.state_dict()[key], value, rtol=0, atol=0, msg=key)
    torch.testing.assert_close(resumed.avatar.gaussians["means"], whole.avatar.gaussians["means"], rtol=0, atol=0)


@pytest.mark.parametrize("override,message", [
    ("deformer/weights=voxel", "deformer.weights must be 'triplane'"),
    ("deformer.knn_std_q=0.1", "deformer.knn_std_q regularises stored attributes"),
    ("densifier=mcmc", "densifier 'mcmc' relocates and perturbs stored"),
    ("loss.scale_local=1.0", "loss.scale_local regularises stored log-scales"),
])  # fmt: skip
def test_settings_that_need_stored_attributes_are_refused(override, message, tmp_path):
    cfg = compose_run(["method=hugs", *fast("hugs"), override])
    with pytest.raises(AvatarkitError, match=message):
        Trainer(cfg, tmp_path)


@pytest.mark.parametrize("iterations,paper,steps", [(30, None, 14), (30, 30, 7000)])
def test_the_fit_takes_the_official_steps_scaled_to_the_run(iterations, paper, steps, tmp_path):
    """optimize_init's 7,000 steps belong to a 15,000-step run; a shorter run shortens them as
    it does every step count, and a run of the official length takes them all."""
    cfg = compose_run(["method=hugs", *fast("hugs"), f"train.iterations={iterations}",
                       *([f"schedule.paper_iterations={paper}"] if paper else [])])  # fmt: skip
    trainer = Trainer(cfg, tmp_path)
    taken = []
    trainer.avatar.deformer.prefit = lambda x, targets, n, stop: taken.append(n) or x
    trainer.train_step()
    trainer.train_step()
    assert taken == [steps]  # once, at the first step
