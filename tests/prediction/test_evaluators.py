"""The batched OffPolicyEvaluator against exact evaluation of the finite benchmarks."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

import safe_cce_envs as envs
from safe_cce.data.dataset import BehaviourDataset, TabularBehaviour, UniformBehaviour, collect
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction.evaluators import OffPolicyEvaluator

S, A = 8, 3


def _setup(steps, seed=0, envs_=10):
    env = envs.make("random_mdp", num_states=S, num_actions=A, seed=4, num_constraints=2,
                    initial_state=None, batch_size=[envs_], horizon=steps)
    ds = collect(env, UniformBehaviour(A), steps, seed=seed)
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    feats = OneHotFeatures(S)
    init = env.model.initial.double() @ torch.eye(S, dtype=torch.float64)
    return env, ds, pop, feats, init


def _truth(env, pop, theta):
    return evaluate_policy(env.model.to(dtype=torch.float64), pop.probs_table(theta, S).double())


THETA = 0.5 * torch.randn(6, S * A, generator=torch.Generator().manual_seed(1))


def _rel_err(out, truth):
    """Largest error over policies, relative to each quantity's scale (max |truth| over policies)."""
    est = torch.cat([out["value"][:, None], out["constraint"]], -1)
    ref = torch.cat([truth["value"][:, None], truth["constraint"]], -1)
    return ((est - ref).abs() / ref.abs().amax(0)).max().item()


def test_closed_form_etd_converges_to_exact_values():
    errs = {}
    # 5,000 transitions (10 paths of 500 steps) and 200,000 (200 paths of 1,000 steps: the same count as
    # 10 x 20,000, collected in a twentieth of the env steps)
    for steps, paths in ((500, 10), (1000, 200)):
        env, ds, pop, feats, init = _setup(steps, envs_=paths)
        ev = OffPolicyEvaluator(ds, pop, feats, gamma=env.gamma, initial_features=init, method="etd-lstd")
        errs[steps * paths] = _rel_err(ev(THETA), _truth(env, pop, THETA))
    # tabular ETD is consistent: at 200k transitions the error is a few percent of each
    # quantity's scale (observed: 3.6% here, 30% at 5k), and it shrinks with T
    assert errs[200_000] < 0.05, errs
    assert errs[200_000] < errs[5_000] / 2, errs


@pytest.fixture(scope="module")
def setup_5000():
    """``_setup(5000)``: 10 paths of 5,000 steps, shared by the incremental-recursion tests."""
    return _setup(5000)


def test_incremental_etd_approaches_closed_form(setup_5000):
    env, ds, pop, feats, init = setup_5000
    lstd = OffPolicyEvaluator(ds, pop, feats, gamma=env.gamma, initial_features=init, method="etd-lstd")(THETA)
    from safe_cce.prediction import decaying_step_size

    inc = OffPolicyEvaluator(ds, pop, feats, gamma=env.gamma, initial_features=init, method="etd",
                             step_size=decaying_step_size(0.05))(THETA)
    truth = _truth(env, pop, THETA)
    # one pass of a stochastic recursion: within 15% of the scale of the values
    scale = truth["value"].abs().max()
    assert (inc["value"] - lstd["value"]).abs().max() < 0.15 * scale


def test_ptd_incremental_approaches_its_fixed_point(setup_5000):
    env, ds, pop, feats, init = setup_5000
    fixed = OffPolicyEvaluator(ds, pop, feats, gamma=env.gamma, initial_features=init, method="ptd-lstd", pt=0.2)(THETA)
    inc = OffPolicyEvaluator(ds, pop, feats, gamma=env.gamma, initial_features=init, method="ptd", pt=0.2,
                             step_size=0.02)(THETA)
    scale = fixed["value"].abs().max()
    assert (inc["value"] - fixed["value"]).abs().max() < 0.15 * scale


def test_batched_equals_per_policy_and_td_input():
    env, ds, pop, feats, init = _setup(100, envs_=200)  # 20,000 transitions in 100 env steps
    for method in ("etd-lstd", "ptd-lstd", "etd"):
        ev = OffPolicyEvaluator(ds, pop, feats, gamma=env.gamma, initial_features=init, method=method)
        batched = ev(THETA)
        for i in range(THETA.shape[0]):
            one = ev(THETA[i : i + 1])
            assert torch.allclose(one["value"], batched["value"][i : i + 1], rtol=1e-8, atol=1e-10)
            assert torch.allclose(one["constraint"], batched["constraint"][i : i + 1], rtol=1e-8, atol=1e-10)
    td = ev(TensorDict({"theta": THETA}, [6]))
    assert td.shape == (6,) and td["constraint"].shape == (6, 2) and (td["ess"] <= 1).all()
    # a target equal to the behaviour policy has ratios 1: ESS fraction 1 and max ratio 1
    same = ev(torch.zeros(1, S * A))
    assert same["ess"].item() == pytest.approx(1.0) and same["max_ratio"].item() == pytest.approx(1.0)


def test_bad_inputs():
    env, ds, pop, feats, init = _setup(300)
    ev = OffPolicyEvaluator(ds, pop, feats, gamma=env.gamma, initial_features=init)
    with pytest.raises(ValueError, match=r"theta must have shape \[N, 24\]"):
        ev(torch.zeros(2, 23))
    with pytest.raises(ValueError, match="initial_features must be"):
        OffPolicyEvaluator(ds, pop, feats, gamma=env.gamma, initial_features=torch.zeros(S + 1))
    with pytest.raises(ValueError, match="method must be one of"):
        OffPolicyEvaluator(ds, pop, feats, gamma=env.gamma, method="td")
    with pytest.raises(ValueError, match="out of range"):
        OffPolicyEvaluator(ds, pop, OneHotFeatures(S - 2), gamma=env.gamma)
    with pytest.raises(ValueError, match="missing keys"):
        OffPolicyEvaluator(ds.transitions().exclude("behaviour_prob"), pop, feats, gamma=env.gamma)


def test_target_needing_an_untaken_action_is_refused():
    env = envs.make("random_mdp", num_states=S, num_actions=A, seed=4, batch_size=[4], horizon=200)
    probs = torch.full((S, A), 0.5)
    probs[:, 2] = 0.0  # the behaviour policy never plays action 2
    ds = collect(env, TabularBehaviour(probs), 200, seed=0)
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    ev = OffPolicyEvaluator(ds, pop, OneHotFeatures(S), gamma=env.gamma)
    with pytest.raises(ValueError, match="behaviour policy never takes it"):
        ev(torch.zeros(1, S * A))
