"""Misuses of the Python API (issue 23): each one refused with a message that says what is wrong and the fix."""
from __future__ import annotations

import pytest
import torch

import safe_cce_envs as envs
from safe_cce.cem import ConstrainedCEM, GaussianSearchDistribution
from safe_cce.data.behaviours import UniformBehaviour
from safe_cce.data.dataset import collect
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction.evaluators import OffPolicyEvaluator
from safe_cce.prediction.oracle import ExactEvaluator
from safe_cce.prediction.statistics import TabularStatistics
from safe_cce.prediction.tabular import TabularEvaluator

pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py


@pytest.fixture(scope="module")
def small():
    env = envs.make("threshold_mdp", num_states=8, batch_size=[4], horizon=10)
    data = collect(env, UniformBehaviour(env.num_actions), 10, seed=0)
    return env, data, SoftmaxPopulation(OneHotFeatures(8), env.num_actions)


def test_collect_with_a_fractional_step_count():
    env = envs.make("threshold_mdp", num_states=8, batch_size=[2])
    with pytest.raises(ValueError, match=r"num_steps must be an integer >= 1 \(steps per env copy\), got 2.5"):
        collect(env, UniformBehaviour(env.num_actions), 2.5)


def test_collect_with_a_behaviour_name_instead_of_a_behaviour():
    env = envs.make("threshold_mdp", num_states=8, batch_size=[2])
    with pytest.raises(TypeError, match=r"behaviour must be a callable .* got 'uniform'; the names .* are for "
                                        r"collect_benchmark"):
        collect(env, "uniform", 5)


def test_collect_with_a_behaviour_of_another_action_count():
    env = envs.make("threshold_mdp", num_states=8, batch_size=[2])  # 4 actions
    with pytest.raises(ValueError, match=r"the behaviour has 3 actions but the env has 4; .* UniformBehaviour\(4\)"):
        collect(env, UniformBehaviour(3), 5)


def test_a_single_theta_vector_is_one_policy(small):
    env, _, pop = small
    ev = ExactEvaluator(env.model, pop)
    theta = torch.zeros(pop.param_dim)
    one = ev(theta)
    assert one.batch_size == torch.Size([1])
    assert torch.allclose(one["value"], ev(theta.unsqueeze(0))["value"])


def test_thresholds_given_as_a_string(small):
    env, _, pop = small
    with pytest.raises(TypeError, match=r"thresholds must be numbers .* got '0': pass e.g. 0.0"):
        ConstrainedCEM(ExactEvaluator(env.model, pop), GaussianSearchDistribution(torch.zeros(pop.param_dim)), "0",
                       num_samples=10)


def test_an_initial_distribution_that_does_not_sum_to_one(small):
    env, data, pop = small
    stats = TabularStatistics.from_dataset(data, 8, env.num_actions)
    beta = env.model.initial
    with pytest.raises(ValueError, match=r"summing to 1; it sums to 2 .* normalise it"):
        TabularEvaluator(stats, pop, gamma=0.9, initial=2 * beta)


def test_an_off_policy_evaluator_with_a_discount_above_one_fails_at_construction(small):
    env, data, pop = small
    with pytest.raises(ValueError, match=r"gamma must be a discount in \[0, 1\), got 1.5"):
        OffPolicyEvaluator(data, pop, OneHotFeatures(8), gamma=1.5)
