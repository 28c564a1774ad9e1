"""LIDRouter: Eq. 1 weights, straight-through gradients, thresholds, fallback to deep."""
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ehope.errors import ConfigError
from ehope.lid import LIDRouter, RouterConfig, beta_schedule


def test_weights_are_eq1():
    router = LIDRouter(RouterConfig(centers=(3.0, 8.0, 14.0), beta=0.7))
    d = torch.tensor([2.0, 9.0, 20.0])
    out = router(d, hard=False)
    c = torch.tensor([3.0, 8.0, 14.0])
    expect = torch.exp(-0.7 * (d[:, None] - c).abs())
    expect = expect / expect.sum(1, keepdim=True)
    torch.testing.assert_close(out.weights, expect)
    torch.testing.assert_close(out.gate, out.weights)
    assert out.index.tolist() == [0, 1, 2] and not out.fallback.any()


def test_straight_through_gradients_reach_centers():
    router = LIDRouter(RouterConfig(centers=(3.0, 8.0, 14.0), beta=0.5))
    d = torch.tensor([4.0, 7.5, 13.0], requires_grad=True)
    out = router(d, hard=True)
    assert torch.equal(out.gate.detach(), torch.nn.functional.one_hot(out.index, 3).float())
    cost = torch.tensor([1.0, 2.0, 4.0])  # e.g. FLOPs of each path
    (out.gate * cost).sum().backward()
    assert router.centers.grad is not None and router.centers.grad.abs().sum() > 0
    assert d.grad is not None and d.grad.abs().sum() > 0
    # The gradient is the soft weights' gradient: identical to the soft gate's.
    soft = LIDRouter(RouterConfig(centers=(3.0, 8.0, 14.0), beta=0.5))
    (soft(d.detach(), hard=False).gate * cost).sum().backward()
    torch.testing.assert_close(router.centers.grad, soft.centers.grad)


def test_centres_learn_to_move():
    router = LIDRouter(RouterConfig(centers=(3.0, 8.0, 14.0), beta=1.0))
    opt = torch.optim.SGD(router.parameters(), lr=0.5)
    d = torch.full((8,), 6.0)
    before = router.centers.detach().clone()
    for _ in range(20):  # reward the shallow path for these frames
        opt.zero_grad()
        (-router(d).gate[:, 0].sum()).backward()
        opt.step()
    assert (router.centers.detach() - before).abs().max() > 0.1


def test_invalid_goes_deep_and_says_so():
    router = LIDRouter()
    d = torch.tensor([2.0, float("nan"), 2.0, float("inf")], requires_grad=True)
    valid = torch.tensor([True, True, False, True])
    out = router(d, valid)
    assert out.index.tolist() == [0, 2, 2, 2]
    assert out.fallback.tolist() == [False, True, True, True]
    assert torch.isfinite(out.weights).all() and torch.isfinite(out.gate).all()
    assert out.describe()[1] == "deep (fallback: invalid LID estimate)" and out.describe()[0] == "shallow"
    out.gate[:, 0].sum().backward()
    assert torch.isfinite(router.centers.grad).all() and torch.isfinite(d.grad).all()


def test_thresholds_equal_argmax_routing():
    router = LIDRouter()
    router.set_thresholds(5.0, 12.0, medium_center=7.0)
    assert math.isclose(router.tau1, 5.0, abs_tol=1e-5) and math.isclose(router.tau2, 12.0, abs_tol=1e-5)
    d = torch.linspace(-5.013, 30.0, 701)  # avoids the exact ties at τ1, τ2
    assert torch.equal(router(d).index, router.threshold_index(d))
    assert router.threshold_index(torch.tensor([4.99, 5.01, 11.99, 12.01])).tolist() == [0, 1, 1, 2]
    with pytest.raises(ConfigError):
        router.set_thresholds(5.0, 4.0)
    with pytest.raises(ConfigError):
        router.set_thresholds(5.0, 12.0, medium_center=13.0)


@settings(max_examples=50, deadline=None)
@given(st.floats(-50, 50), st.floats(0.01, 50), st.floats(0.1, 30), st.floats(0.01, 20))
def test_threshold_rule_holds_for_any_centres_and_beta(d, gap1, gap2, beta):
    c1 = 1.0
    router = LIDRouter(RouterConfig(centers=(c1, c1 + gap1, c1 + gap1 + gap2), beta=beta))
    out = router(torch.tensor([d]))
    w = out.weights[0].detach()
    assert math.isclose(float(w.sum()), 1.0, rel_tol=1e-5)
    # Away from the boundaries (where float ties can go either way), argmax = threshold rule.
    if min(abs(d - router.tau1), abs(d - router.tau2)) > 1e-3:
        assert int(out.index) == int(router.threshold_index(torch.tensor([d]))[0])


def test_beta_schedule_and_annealing():
    for kind in ("exp", "linear", "cosine"):
        values = [beta_schedule(s, 100, 0.5, 10.0, kind) for s in range(0, 101, 10)]
        assert math.isclose(values[0], 0.5) and math.isclose(values[-1], 10.0)
        assert all(a <= b + 1e-12 for a, b in zip(values, values[1:]))
    assert beta_schedule(1000, 100) == beta_schedule(100, 100)
    assert math.isclose(beta_schedule(50, 100, 1.0, 100.0, "exp"), 10.0)
    router = LIDRouter(RouterConfig(beta_start=0.5, beta_end=8.0))
    assert math.isclose(router.anneal(100, 100), 8.0)
    # Higher β → sharper (closer to one-hot) weights.
    d = torch.tensor([6.0])
    router.beta = 0.1
    soft = router(d, hard=False).weights.max()
    router.beta = 10.0
    assert router(d, hard=False).weights.max() > soft
    with pytest.raises(ValueError):
        router.beta = 0.0
    with pytest.raises(ValueError):
        beta_schedule(1, 10, kind="step")


def test_config_validation_and_state_dict_roundtrip():
    with pytest.raises(ConfigError):
        RouterConfig(centers=(3.0, 2.0, 5.0))
    with pytest.raises(ConfigError):
        RouterConfig(anneal="sigmoid")
    a = LIDRouter()
    a.set_thresholds(4.0, 9.0)
    a.beta = 3.0
    b = LIDRouter()
    b.load_state_dict(a.state_dict())
    assert b.beta == 3.0 and torch.equal(a.centers, b.centers)
