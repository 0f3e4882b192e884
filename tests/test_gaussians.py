import torch

from avatarkit.gaussians import GaussianSet


def make_set(n=6):
    g = GaussianSet({"means": torch.randn(n, 3), "opacities": torch.randn(n, 1)}, {"binding": torch.arange(n)})
    opt = g.make_optimizer({"means": 0.1, "opacities": 0.1})
    (g["means"].square().sum() + g["opacities"].sum()).backward()
    opt.step()
    return g, opt


def moments(g, opt, name):
    return opt.state[g[name]]["exp_avg"]


def test_extend_appends_values_and_zero_moments():
    g, opt = make_set()
    before = moments(g, opt, "means").clone()
    new = {"means": torch.ones(2, 3), "opacities": torch.zeros(2, 1), "binding": torch.tensor([9, 9])}
    g.extend(new)
    assert len(g) == 8
    assert torch.equal(g["means"][-2:].detach(), torch.ones(2, 3))
    assert torch.equal(moments(g, opt, "means")[:6], before)
    assert torch.equal(moments(g, opt, "means")[6:], torch.zeros(2, 3))
    assert g["binding"].tolist() == [0, 1, 2, 3, 4, 5, 9, 9]


def test_keep_selects_parameters_attributes_and_moments_alike():
    g, opt = make_set()
    mask = torch.tensor([True, False, True, True, False, False])
    means, m = g["means"].detach()[mask], moments(g, opt, "means")[mask]
    g.keep(mask)
    assert torch.equal(g["means"].detach(), means)
    assert torch.equal(moments(g, opt, "means"), m)
    assert g["binding"].tolist() == [0, 2, 3]
    # The optimiser keeps working on the new tensors.
    g["means"].sum().backward()
    opt.step()


def test_reset_zeroes_moments_of_that_parameter_only():
    g, opt = make_set()
    g.reset("opacities", torch.full((6, 1), -4.0))
    assert torch.equal(moments(g, opt, "opacities"), torch.zeros(6, 1))
    assert moments(g, opt, "means").abs().sum() > 0


def test_optimizer_is_fused_adam_and_steps_as_the_per_op_adam():
    torch.manual_seed(0)
    values = {"means": torch.randn(50, 3), "sh_rest": torch.randn(50, 15, 3), "opacities": torch.randn(50, 1)}
    lrs = {"means": 1e-2, "sh_rest": 1e-3, "opacities": 5e-2}
    g = GaussianSet({k: v.clone() for k, v in values.items()})
    fused = g.make_optimizer(lrs, eps=1e-15)
    net = torch.nn.Linear(3, 2)  # a group added later, as the trainer adds the deformer's
    fused.add_param_group({"params": [net.weight], "lr": 1e-3, "name": "net"})
    names = list(g.params)
    ref_params = [torch.nn.Parameter(values[k].clone()) for k in names] + [torch.nn.Parameter(net.weight.detach().clone())]
    ref = torch.optim.Adam([{"params": [p], "lr": r} for p, r in zip(ref_params, [*(lrs[k] for k in names), 1e-3])],
                           lr=0.0, eps=1e-15, foreach=False)  # fmt: skip
    assert fused.defaults["fused"] is True
    params = [*g.params.values(), net.weight]
    for step in range(30):
        grads = [torch.randn_like(p) * (1 + step) for p in params]
        for p, q, grad in zip(params, ref_params, grads):
            p.grad, q.grad = grad.clone(), grad.clone()
        versions = [p._version for p in params]
        fused.step()
        ref.step()
        assert all(p._version > v for p, v in zip(params, versions))  # caches keyed on versions see the update
    for p, q in zip(params, ref_params):
        torch.testing.assert_close(p.detach(), q.detach(), rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(fused.state[p]["exp_avg_sq"], ref.state[q]["exp_avg_sq"], rtol=1e-6, atol=0)


def test_the_two_shape_forms_describe_the_same_gaussians():
    from avatarkit.gaussians import CovarianceGaussians, QuatScaleGaussians

    g = torch.Generator().manual_seed(1)
    n = 40
    common = dict(means=torch.randn(n, 3, generator=g), opacities=torch.rand(n, generator=g),
                  sh=torch.randn(n, 4, 3, generator=g))  # fmt: skip
    scales = torch.rand(n, 3, generator=g) * 0.2 + 0.01
    a = QuatScaleGaussians(quats=torch.randn(n, 4, generator=g) * 3, scales=scales, **common)  # unnormalised
    b = CovarianceGaussians(covars=a.covariances(), **common)
    assert a.raster_shape()["covars"] is None and b.raster_shape()["quats"] is None
    # the principal standard deviations agree whichever form holds them (eigvalsh sorts them)
    torch.testing.assert_close(b.axis_scales(), scales.sort(-1).values, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(a.axis_scales(), scales)
    # a covariance's quaternion and scales rebuild that covariance
    rebuilt = QuatScaleGaussians(quats=b.quat_scale()[0], scales=b.quat_scale()[1], **common)
    torch.testing.assert_close(rebuilt.covariances(), b.covars, rtol=1e-4, atol=1e-7)
    q, _ = a.quat_scale()
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(n))
