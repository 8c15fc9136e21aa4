"""Trajectory bootstrap of the off-policy estimates (OffPolicyEvaluator.bootstrap)."""
from __future__ import annotations

import pytest
import torch

import safe_cce_envs as envs
from safe_cce.data.dataset import UniformBehaviour, collect
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction.evaluators import OffPolicyEvaluator

S, A = 8, 3
THETA = 0.5 * torch.randn(4, S * A, generator=torch.Generator().manual_seed(1))


def _data(envs_, steps, seed):
    env = envs.make("random_mdp", num_states=S, num_actions=A, seed=4, initial_state=None,
                    batch_size=[envs_], horizon=steps)
    return env, collect(env, UniformBehaviour(A), steps, seed=seed).transitions()


def _evaluator(env, td):
    init = env.model.initial.double() @ torch.eye(S, dtype=torch.float64)
    return OffPolicyEvaluator(td, SoftmaxPopulation(OneHotFeatures(S), A), OneHotFeatures(S), gamma=env.gamma,
                              initial_features=init, method="etd-lstd")


def test_replicates_are_whole_trajectories_redrawn():
    """Two trajectories X, Y: every replicate is the estimate on XX, XY, YX or YY (built by hand)."""
    env, td = _data(2, 30, seed=0)
    X, Y = td[:30], td[30:]
    assert bool(X["is_init"][0]) and bool(Y["is_init"][0])
    by_hand = [_evaluator(env, torch.cat([a, b]))(THETA)["value"] for a, b in ((X, X), (X, Y), (Y, X), (Y, Y))]
    boot = _evaluator(env, td).bootstrap(THETA, replicates=12, seed=3)
    assert boot.batch_size == torch.Size([12, 4]) and boot["constraint"].shape == (12, 4, 1)
    for b in range(12):
        assert any(torch.allclose(boot["value"][b], v, rtol=1e-9, atol=1e-12) for v in by_hand), b
    seen = {min(range(4), key=lambda i: float((boot["value"][b] - by_hand[i]).abs().max())) for b in range(12)}
    assert len(seen) >= 2  # it does redraw


def test_identical_trajectories_give_zero_spread_and_seed_repeats():
    env, td = _data(1, 40, seed=0)
    ev = _evaluator(env, torch.cat([td, td, td]))
    boot = ev.bootstrap(THETA, replicates=5, seed=0)
    torch.testing.assert_close(boot["value"].std(0), torch.zeros(4, dtype=boot["value"].dtype), atol=1e-9, rtol=0)
    torch.testing.assert_close(boot["value"][0], ev(THETA)["value"], rtol=1e-9, atol=1e-12)
    again = ev.bootstrap(THETA, replicates=5, seed=0)
    assert torch.equal(again["value"], boot["value"])


def test_bootstrap_std_matches_the_spread_over_independent_datasets():
    """Independent truth: 30 fresh datasets of the same size; the bootstrap on one dataset
    should see the same sampling spread (within a factor of 2)."""
    env, _ = _data(50, 20, seed=0)
    fresh = torch.stack([_evaluator(env, _data(50, 20, seed=100 + k)[1])(THETA)["value"] for k in range(30)])
    true_sd = fresh.std(0)
    boot_sd = _evaluator(env, _data(50, 20, seed=7)[1]).bootstrap(THETA, replicates=40, seed=0)["value"].std(0)
    ratio = boot_sd / true_sd
    assert ((ratio > 0.5) & (ratio < 2.0)).all(), ratio


def test_bad_replicates_are_rejected():
    env, td = _data(2, 10, seed=0)
    with pytest.raises(ValueError, match="replicates must be at least 2"):
        _evaluator(env, td).bootstrap(THETA, replicates=1)
    env, one = _data(1, 10, seed=0)
    with pytest.raises(ValueError, match="this dataset has 1"):
        _evaluator(env, one).bootstrap(THETA)
