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
