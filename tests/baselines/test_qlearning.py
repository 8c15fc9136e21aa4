"""Batched tabular Q-learning against value iteration's exact optimum."""
from __future__ import annotations

import pytest
import torch

import safe_cce_envs as envs
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.baselines.qlearning import q_learning
from safe_cce.cmdp.solvers import value_iteration


def test_threshold_mdp_learns_the_unconstrained_optimum():
    env = envs.make("threshold_mdp", batch_size=[4])
    out = q_learning(env, 4000, seed=0)
    assert out["policy"].shape == (4, 400, 4)
    exact = evaluate_policy(env.model.to(dtype=torch.float64), out["policy"])
    # unconstrained optimum from state 0: stay in block 0, 10 / (1 - 0.9) = 100 (and G = 50)
    assert torch.allclose(exact["value"], torch.full((4,), 100.0, dtype=torch.float64))
    assert torch.allclose(exact["constraint"][:, 0], torch.full((4,), 50.0, dtype=torch.float64))


@pytest.mark.parametrize("maximize", [True, False])
def test_small_random_mdp_close_to_value_iteration(maximize):
    env = envs.make("random_mdp", num_states=5, num_actions=2, seed=1, batch_size=[3], initial_state=None)
    model = env.model.to(dtype=torch.float64)
    vi = value_iteration(model, maximize=maximize)
    out = q_learning(env, 4000, maximize=maximize, seed=1)  # measured: within 0.4% (max), 0.0% (min)
    got = evaluate_policy(model, out["policy"])["value"]
    # greedy policies of converged Q tables are optimal; allow 2% of the value range for
    # pairs visited too rarely to have settled
    spread = (value_iteration(model, maximize=True).value - value_iteration(model, maximize=False).value).abs()
    assert ((got - vi.value).abs() <= 0.02 * spread).all(), (got, vi.value)
    assert (out["visits"].sum((-1, -2)) == 4000).all()


def test_seeded_and_validated():
    env = envs.make("threshold_mdp", batch_size=[2])
    a, b = q_learning(env, 200, seed=3), q_learning(env, 200, seed=3)
    assert torch.equal(a["q"], b["q"])
    with pytest.raises(ValueError, match="num_steps"):
        q_learning(env, 0)
    with pytest.raises(ValueError, match="epsilon"):
        q_learning(env, 10, epsilon=1.5)
