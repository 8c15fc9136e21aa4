"""Feature maps and policy populations against hand-computed values."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded, Categorical

from safe_cce.modules.features import (
    ChebyshevFeatures,
    OneHotFeatures,
    PolynomialFeatures,
    RadialBasisFeatures,
    bounds_from_spec,
    state_action_features,
)
from safe_cce.modules.policies import NeuralPopulation, SoftmaxPopulation


def test_one_hot_features_and_td_module():
    f = OneHotFeatures(4, out_key="phi")
    td = TensorDict({"observation": torch.tensor([3, 0])}, [2])
    f(td)
    assert torch.equal(td["phi"], torch.tensor([[0.0, 0, 0, 1], [1, 0, 0, 0]]))
    with pytest.raises(ValueError, match="out of range"):
        f(torch.tensor([4]))


def test_chebyshev_matches_cosine_identity():
    # T_k(cos t) = cos(k t): an independent closed form of the recursion
    f = ChebyshevFeatures(5, low=[-1.0], high=[1.0])
    t = torch.linspace(0.1, 3.0, 7)
    out = f(torch.cos(t).unsqueeze(-1))
    expected = torch.stack([torch.cos(k * t) for k in range(6)], dim=-1)
    assert torch.allclose(out, expected, atol=1e-5)


def test_chebyshev_multidim_layout_and_scaling_from_spec():
    spec = Categorical(n=11, shape=())
    f = ChebyshevFeatures.from_spec(spec, 2)
    # state 0 -> x=-1, 5 -> 0, 10 -> 1
    assert torch.allclose(f(torch.tensor([0, 5, 10])), torch.tensor([[1.0, -1, 1], [1, 0, -1], [1, 1, 1]]))
    box = Bounded(low=torch.tensor([0.0, -2.0]), high=torch.tensor([2.0, 2.0]), shape=(2,))
    g = ChebyshevFeatures.from_spec(box, 2)
    assert g.dim == 1 + 2 * 2
    out = g(torch.tensor([[1.0, 2.0]]))  # scaled (0, 1): [1, T1=(0,1), T2=(-1,1)]
    assert torch.allclose(out, torch.tensor([[1.0, 0.0, 1.0, -1.0, 1.0]]))
    low, high = bounds_from_spec(box)
    assert torch.equal(low, torch.tensor([0.0, -2.0])) and torch.equal(high, torch.tensor([2.0, 2.0]))


def test_polynomial_and_rbf():
    p = PolynomialFeatures(3, low=[0.0], high=[2.0])
    assert torch.allclose(p(torch.tensor([[2.0]])), torch.tensor([[1.0, 1.0, 1.0, 1.0]]))
    assert torch.allclose(p(torch.tensor([[0.5]])), torch.tensor([[1.0, -0.5, 0.25, -0.125]]))
    r = RadialBasisFeatures(3, low=[0.0], high=[1.0], width=0.5, bias=True)
    out = r(torch.tensor([[0.5]]))  # scaled x = 0, centres -1, 0, 1
    e = math.exp(-1 / (2 * 0.25))
    assert torch.allclose(out, torch.tensor([[e, 1.0, e, 1.0]]), atol=1e-6)


def test_state_action_features_blocks():
    psi = state_action_features(torch.tensor([[1.0, 2.0, 3.0]]), 3)
    assert psi.shape == (1, 3, 9)
    assert torch.equal(psi[0, 1], torch.tensor([0.0, 0, 0, 1, 2, 3, 0, 0, 0]))


def test_softmax_population_equals_theta_dot_psi():
    feats = ChebyshevFeatures(3, low=[0.0], high=[9.0])
    pop = SoftmaxPopulation(feats, num_actions=4, temperature=0.5)
    g = torch.Generator().manual_seed(0)
    theta = torch.randn(6, pop.param_dim, generator=g)
    obs = torch.tensor([0, 3, 9, 5, 1])
    lp = pop.log_probs(theta, obs)
    assert lp.shape == (6, 5, 4)
    # independent: logits = theta^T psi(s, a) / tau, looped by hand
    psi = state_action_features(feats(obs), 4)  # [T, A, d]
    for n in range(6):
        manual = torch.log_softmax(psi @ theta[n] / 0.5, dim=-1)
        assert torch.allclose(lp[n], manual, atol=1e-5)
    lpa = pop.log_prob(theta, obs, torch.tensor([0, 1, 2, 3, 0]))
    assert torch.allclose(lpa[:, 2], lp[:, 2, 2])


def test_population_rejects_bad_theta():
    pop = SoftmaxPopulation(OneHotFeatures(3), num_actions=2)
    with pytest.raises(ValueError, match=r"\[N, 6\]"):
        pop.log_probs(torch.zeros(2, 5), torch.tensor([0]))
    with pytest.raises(ValueError, match="NaN"):
        pop.log_probs(torch.full((1, 6), float("nan")), torch.tensor([0]))


def test_neural_population_matches_network_and_roundtrips():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 2))
    pop = NeuralPopulation(net, num_actions=2)
    theta0 = pop.initial_theta()
    assert theta0.shape == (3 * 8 + 8 + 8 * 2 + 2,)
    x = torch.randn(7, 3)
    g = torch.Generator().manual_seed(1)
    theta = theta0 + 0.1 * torch.randn(4, theta0.numel(), generator=g)
    lp = pop.log_probs(theta, x)
    assert lp.shape == (4, 7, 2)
    for n in range(4):
        params = pop.unflatten(theta[n : n + 1])[0]
        with params.to_module(net):
            ref = torch.log_softmax(net(x), -1)
        assert torch.allclose(lp[n], ref, atol=1e-5)
    assert torch.equal(pop.flatten(pop.unflatten(theta)), theta)


def test_member_actor_samples_from_the_member():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    pop = SoftmaxPopulation(OneHotFeatures(2), num_actions=3)
    theta = torch.tensor([0.0, 0.0, 2.0, 0.0, 0.0, -1.0])  # [A=3, F=2] rows per action
    actor = pop.actor(theta)
    td = TensorDict({"observation": torch.zeros(20000, dtype=torch.long)}, [20000])
    with set_exploration_type(ExplorationType.RANDOM):
        out = actor(td)
    freq = torch.bincount(out["action"], minlength=3).float() / 20000
    expected = torch.softmax(torch.tensor([0.0, 0.0, 0.0]), -1)  # state 0: logits theta[a, 0] = 0, 2?
    expected = torch.softmax(theta.view(3, 2)[:, 0], -1)
    assert torch.allclose(freq, expected, atol=0.02)  # 20000 draws: std < 0.004
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = actor(TensorDict({"observation": torch.tensor([1])}, [1]))
    assert det["action"].item() == int(theta.view(3, 2)[:, 1].argmax())


class _NetWithBuffers(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3, 2)
        self.register_buffer("shift", torch.tensor([0.5, -0.5]))
        self.register_buffer("count", torch.tensor(3, dtype=torch.long))  # an integer buffer

    def forward(self, x):
        return self.lin(x) + self.shift * self.count


def test_neural_population_searches_parameters_only_and_keeps_buffers():
    net = _NetWithBuffers()
    pop = NeuralPopulation(net, num_actions=2)
    assert pop.param_dim == 3 * 2 + 2  # the Linear's weight and bias; no buffer
    x = torch.randn(5, 3)
    theta = pop.initial_theta().expand(3, -1).clone()
    theta[1, -2:] += torch.tensor([1.0, -1.0])  # move member 1's bias only
    logp = pop.log_probs(theta, x)
    torch.testing.assert_close(logp[0], torch.log_softmax(net(x), -1))  # buffers still applied
    shifted = net.lin(x) + torch.tensor([1.0, -1.0]) + net.shift * net.count
    torch.testing.assert_close(logp[1], torch.log_softmax(shifted, -1))


def test_neural_population_without_parameters_is_rejected():
    with pytest.raises(ValueError, match="no parameters"):
        NeuralPopulation(nn.Identity(), num_actions=2)


def test_neural_population_over_state_indices_feeds_the_network_one_hot_rows():
    """num_states: the population reads indices, the network gets the float one-hot rows (by hand)."""
    net = nn.Linear(3, 2)
    pop = NeuralPopulation(net, 2, num_states=3)
    theta = pop.initial_theta()
    with torch.no_grad():
        by_hand = torch.log_softmax(net(torch.eye(3)[[2, 0, 2]]), -1)
        assert torch.allclose(pop.log_probs(theta, torch.tensor([2, 0, 2]))[0], by_hand)
    with pytest.raises(ValueError, match=r"reads state indices in \[0, 3\)"):
        pop.log_probs(theta, torch.tensor([3]))
    with pytest.raises(ValueError, match="reads state indices"):
        pop.log_probs(theta, torch.eye(3))
    with pytest.raises(ValueError, match="pass one"):
        NeuralPopulation(net, 2, num_states=3, obs_scale=([0.0], [1.0]))


def test_a_family_built_for_fewer_states_says_how_many_it_was_built_for():
    """CliffWalking has 48 states; a family built for 47 meets state 47: the error names both counts."""
    states = torch.tensor([0, 47])
    with pytest.raises(ValueError, match=r"got min 0, max 47\. These OneHotFeatures were built for 47 states"):
        OneHotFeatures(47).features(states)
    with pytest.raises(ValueError, match=r"got min 0, max 47\. This population's OneHotFeatures were built for 47"):
        SoftmaxPopulation(OneHotFeatures(47), num_actions=4).preprocess(states)
