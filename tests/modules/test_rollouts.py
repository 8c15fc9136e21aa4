"""Exact policy evaluation (a linear solve) against batched Monte Carlo rollouts of the env."""
from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

import safe_cce_envs as envs
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation


@pytest.mark.parametrize(
    "name, kwargs",
    [
        ("random_mdp", dict(num_states=12, num_actions=3, seed=3, num_constraints=2)),
        ("chain_walk", dict(num_states=320, seed=1, gamma=0.9, initial_state=290)),
        ("threshold_mdp", dict()),
    ],
)
def test_exact_value_matches_monte_carlo(name, kwargs):
    B, H = 2000, 160  # gamma^H <= 0.9^160 ~ 5e-8: the truncated tail is negligible
    env = envs.make(name, batch_size=[B], horizon=H, **kwargs)
    pop = SoftmaxPopulation(OneHotFeatures(env.num_states), env.num_actions)
    theta = torch.randn(pop.param_dim, generator=torch.Generator().manual_seed(0))
    table = pop.probs_table(theta, env.num_states)[0]
    exact = evaluate_policy(env.model.to(dtype=torch.float64), table.double())

    env.set_seed(5)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        td = env.rollout(H, pop.actor(theta), break_when_any_done=False)
    discount = env.gamma ** torch.arange(H, dtype=torch.float64)
    returns = (td["next", "reward"].squeeze(-1).double() * discount).sum(-1)  # [B]
    cost_returns = (td["next", "cost"].double() * discount[:, None]).sum(1)  # [B, K]
    for sample, truth in [(returns, exact["value"]), *zip(cost_returns.T, exact["constraint"])]:
        se = sample.std() / B**0.5
        # 4.5 standard errors: a false alarm has probability < 1e-5 per comparison
        assert abs(sample.mean() - truth) < 4.5 * se + 1e-6, (name, sample.mean().item(), truth.item(), se.item())


def _horizon_value(model, table, H):
    """Exact expected H-step discounted returns (reward, costs) from the start distribution."""
    P = torch.einsum("sa,sat->st", table, model.transition)
    r = torch.cat([(table * model.reward).sum(-1, keepdim=True), torch.einsum("sa,sak->sk", table, model.cost)], -1)
    U = torch.zeros_like(r)
    for _ in range(H):
        U = r + model.gamma * P @ U
    return model.initial @ U


def test_rollout_returns_per_episode_across_auto_resets():
    """Horizon 5, 50 steps: ten episodes per path. Each episode's return (discount restarting at its
    first step) estimates the exact 5-step value; the sum across resets (the old result) is far off."""
    from safe_cce.modules.rollouts import episode_statistics, rollout_returns, table_actor

    Bp, H = 2000, 5
    env = envs.make("random_mdp", num_states=12, num_actions=3, seed=3, batch_size=[Bp], horizon=H)
    model = env.model.to(dtype=torch.float64)
    table = torch.full((12, 3), 1 / 3, dtype=torch.float64)
    truth = _horizon_value(model, table, H)
    out = rollout_returns(env, table_actor(table.float()), 50, seed=0)
    assert out["num_episodes"].eq(10).all() and out["episode_done"][:, :10].all()
    pooled = episode_statistics(out)
    assert int(pooled["episodes"]) == 10 * Bp
    for est, se, ref in [(pooled["value"], pooled["value_sem"], truth[0]),
                         (out["value"].mean(), out["value"].std() / Bp ** 0.5, truth[0]),
                         (pooled["constraint"][0], pooled["constraint_sem"][0], truth[1])]:
        assert abs(est - ref) < 4.5 * se + 1e-9, (est, ref, se)
    # the curve restarts at each reset: at the last step it holds the last episode's return only
    assert torch.equal(out["value_curve"][:, H - 1], out["value"])
    torch.testing.assert_close(out["value_curve"][:, -1], out["episode_value"][:, 9], rtol=1e-12, atol=1e-12)


def test_rollout_returns_without_resets_are_the_plain_discounted_sums():
    from safe_cce.modules.rollouts import rollout_returns, table_actor

    env = envs.make("threshold_mdp", batch_size=[3], horizon=20)
    actor = table_actor(torch.full((400, 4), 0.25))
    out = rollout_returns(env, actor, 20, seed=4)
    env.set_seed(4)
    with torch.random.fork_rng(), set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(4)
        td = env.rollout(20, actor, break_when_any_done=False)
    discount = env.gamma ** torch.arange(20, dtype=torch.float64)
    assert torch.equal(out["value"], (td["next", "reward"][..., 0].double() * discount).cumsum(-1)[:, -1])
    assert torch.equal(out["episode_value"][:, 0], out["value"]) and out["num_episodes"].eq(1).all()


def test_one_standard_error_by_hand_and_nan_for_one_run():
    """The one standard error (every Monte Carlo: evaluate, Figs. 8 and 9): std/sqrt(n); one run has none."""
    import math

    from safe_cce.modules.rollouts import mean_and_standard_error
    from safe_cce.utils.formatting import fmt_se

    x = torch.tensor([[1.0, 10.0], [2.0, 10.0], [6.0, 10.0]], dtype=torch.float64)
    mean, se = mean_and_standard_error(x)
    by_hand = math.sqrt(((1 - 3) ** 2 + (2 - 3) ** 2 + (6 - 3) ** 2) / 2) / math.sqrt(3)
    assert mean.tolist() == [3.0, 10.0] and se[0].item() == pytest.approx(by_hand) and se[1].item() == 0.0
    _, se1 = mean_and_standard_error(x[:1])
    assert torch.isnan(se1).all()
    assert fmt_se(float(se1[0])) == "n/a (one run)" and fmt_se(0.5, ".3f") == "0.500"

