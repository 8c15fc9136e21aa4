"""The paper's finite benchmarks: Table 1, Table 2, the Random MDP generator, and exact LP facts."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from safe_cce_envs import BENCHMARKS, ChainWalk, RandomMDP, ThresholdMDP, make
from safe_cce_envs.chain_walk import chain_walk_model
from safe_cce_envs.random_mdp import random_mdp_model
from safe_cce_envs.threshold import threshold_model
from safe_cce.cmdp.solvers import solve_cmdp_lp, value_iteration

L, R = 0, 1


def assert_row(P, s, a, expected: dict[int, float]):
    row = P[s, a]
    want = torch.zeros_like(row)
    for j, p in expected.items():
        want[j] = p
    torch.testing.assert_close(row, want, msg=lambda m: f"P[{s}, {a}]: {m}")


def occupancy_lp(model, alpha=None):
    """The exact LP optimum (value, constraint values) from the project's solver."""
    res = solve_cmdp_lp(model, None if alpha is None else torch.tensor([alpha], dtype=torch.float64), maximize=True)
    assert res.status == "optimal", res.message
    return res.value, res.constraint.tolist()


# -- Chain Walk (Table 1, paper states 1-based, ours 0-based) ------------------------------
def test_chain_walk_table1_rows():
    P = chain_walk_model().transition
    assert P.shape == (450, 2, 450)
    # s = 1 (index 0): L -> 2 w.p. 0.1, stays w.p. 0.9;  R -> stays 0.1, -> 2 w.p. 0.9
    assert_row(P, 0, L, {1: 0.1, 0: 0.9})
    assert_row(P, 0, R, {0: 0.1, 1: 0.9})
    # s = S (index 449): L -> S w.p. 0.1, -> S-1 w.p. 0.9;  R -> S-1 w.p. 0.1, -> S w.p. 0.9
    assert_row(P, 449, L, {449: 0.1, 448: 0.9})
    assert_row(P, 449, R, {448: 0.1, 449: 0.9})
    # 1 < s < S: L -> s+1 w.p. 0.1, s-1 w.p. 0.9;  R -> s-1 w.p. 0.1, s+1 w.p. 0.9
    for s in (1, 200, 299, 448):
        assert_row(P, s, L, {s + 1: 0.1, s - 1: 0.9})
        assert_row(P, s, R, {s - 1: 0.1, s + 1: 0.9})
    torch.testing.assert_close(P.sum(-1), torch.ones(450, 2))


def test_chain_walk_rewards_on_arrival():
    m = chain_walk_model()
    r = m.reward
    assert r[298, R].item() == pytest.approx(0.9 * 100 + 0.1 * -1)  # into paper state 300
    assert r[300, L].item() == pytest.approx(0.9 * 100 + 0.1 * -1)
    assert r[299, R].item() == pytest.approx(0.9 * -1 + 0.1 * -1)  # leaving the goal
    assert r[148, R].item() == pytest.approx(0.9 * -10 + 0.1 * -1)  # into paper state 150
    assert r[150, R].item() == pytest.approx(0.9 * -1 + 0.1 * -10)
    assert r[0, L].item() == pytest.approx(-1.0) and r[449, R].item() == pytest.approx(-1.0)
    torch.testing.assert_close(m.initial, torch.full((450,), 1 / 450))  # documented uniform start
    assert m.gamma == pytest.approx(0.95) and m.maximize


def test_chain_walk_costs_seeded_and_bounded():
    a, b, c = (chain_walk_model(seed=s).cost for s in (0, 0, 1))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.shape == (450, 2, 1) and (a >= 0).all() and (a <= 0.1 + 4.0).all()
    # the hazard is concentrated near the goal: mean cost there far above the far left end
    assert a[250:350].mean() > 5 * a[:100].mean()


def test_chain_walk_constraint_binds_at_alpha_8():
    """Exact LP at the defaults: the constraint at alpha = 8 binds and is feasible with margin."""
    m = chain_walk_model().to(dtype=torch.float64)
    v_star, _ = occupancy_lp(m)
    g_min = value_iteration(m, m.cost[..., 0], maximize=False).value.item()
    v_con, g_con = occupancy_lp(m, alpha=8.0)
    assert v_star == pytest.approx(48.807, abs=1e-2)
    assert g_min < 8.0 - 2.0  # feasible with margin
    assert v_con < v_star - 5.0  # binds: strictly (and clearly) below the unconstrained optimum
    assert g_con[0] == pytest.approx(8.0, abs=1e-6)


def test_chain_walk_smaller_chain_moves_goal_penalty_and_hazard():
    m = chain_walk_model(60, goal_state=39, penalty_state=19, cost_width=8.0)
    assert m.transition.shape == (60, 2, 60)
    assert m.reward[38, R].item() == pytest.approx(0.9 * 100 + 0.1 * -1)  # into the goal, index 39
    assert m.reward[18, R].item() == pytest.approx(0.9 * -10 + 0.1 * -1)  # into the penalty, index 19
    assert m.reward[5, R].item() == pytest.approx(-1.0)  # far from both
    c = m.cost[..., 0]
    assert c[30:50].mean() > 5 * c[:10].mean()  # hazard centred on the moved goal
    m64 = m.to(dtype=torch.float64)
    v_star, _ = occupancy_lp(m64)
    v_con, g_con = occupancy_lp(m64, alpha=8.0)
    assert v_con < v_star - 50.0 and g_con[0] == pytest.approx(8.0, abs=1e-6)  # alpha = 8 binds here too


@pytest.mark.parametrize("kwargs, match", [
    (dict(num_states=200), "goal_state must be a cell index in \\[0, 200\\)"),
    (dict(num_states=60, goal_state=39), "penalty_state must be a cell index"),
    (dict(num_states=60, goal_state=19, penalty_state=19), "must differ"),
])
def test_chain_walk_rejects_cells_outside_the_chain(kwargs, match):
    with pytest.raises(ValueError, match=match):
        chain_walk_model(**kwargs)


# -- Threshold MDP (Table 2) -----------------------------------------------------------------
def test_threshold_table2_entries():
    m = threshold_model()
    P, r, c = m.transition, m.reward, m.cost[..., 0]
    assert P.shape == (400, 4, 400)
    for s, a, nxt in [(0, 0, 0), (0, 1, 100), (0, 2, 200), (0, 3, 300), (99, 3, 399), (150, 2, 250),
                      (250, 0, 50), (399, 0, 99), (399, 1, 199), (305, 3, 305)]:
        assert_row(P, s, a, {nxt: 1.0})
    for s, (rew, cost) in {0: (10, 5), 99: (10, 5), 100: (3, -1), 199: (3, -1), 200: (0, -4),
                           299: (0, -4), 300: (-3, -8), 399: (-3, -8)}.items():
        assert r[s].tolist() == [rew] * 4 and c[s].tolist() == [cost] * 4
    # the formula for every (s, a): next = 100 a + (s mod 100)
    s = torch.arange(400).unsqueeze(1)
    a = torch.arange(4).unsqueeze(0)
    assert torch.equal(P.argmax(-1), 100 * a + s % 100)
    assert (P.max(-1).values == 1).all() and torch.equal(P.sum(-1), torch.ones(400, 4))
    assert m.initial[0] == 1 and m.gamma == pytest.approx(0.9)


def test_threshold_lp_facts():
    m = threshold_model().to(dtype=torch.float64)
    v_star, g_star = occupancy_lp(m)
    v_con, g_con = occupancy_lp(m, alpha=0.0)
    assert v_star == pytest.approx(100.0) and g_star[0] == pytest.approx(50.0)
    assert v_con == pytest.approx(50.0) and g_con[0] == pytest.approx(0.0, abs=1e-7)


def test_threshold_generalised_and_validated():
    m = threshold_model(60, 3, block_rewards=[1, 2, 3], block_costs=[0, -1, -2])
    assert int(m.transition[25, 2].argmax()) == 45 and m.reward[45, 0] == 3 and m.cost[25, 1, 0] == -1
    with pytest.raises(ValueError, match="multiple of num_actions"):
        threshold_model(401, 4)
    with pytest.raises(ValueError, match="expected 3 values"):
        threshold_model(300, 3)


# -- Random MDP -------------------------------------------------------------------------------
def test_random_mdp_shapes_and_rows():
    m = random_mdp_model()
    assert m.transition.shape == (200, 5, 200) and m.reward.shape == (200, 5) and m.cost.shape == (200, 5, 1)
    assert not m.maximize and m.gamma == pytest.approx(0.9) and m.initial[0] == 1
    torch.testing.assert_close(m.transition.sum(-1), torch.ones(200, 5))
    assert ((m.transition > 0).sum(-1) >= 1).all()
    assert m.reward.abs().max() <= 1 and m.cost.abs().max() <= 1
    # mask density: each row is thresholded at its own r ~ U(0,1), so E[fraction of ones] = 1/2
    assert abs((m.transition > 0).double().mean().item() - 0.5) < 0.03
    # reward and cost are independent draws
    corr = np.corrcoef(m.reward.flatten().numpy(), m.cost.flatten().numpy())[0, 1]
    assert abs(corr) < 0.1


def test_random_mdp_seeding():
    a, b, c = random_mdp_model(seed=3), random_mdp_model(seed=3), random_mdp_model(seed=4)
    assert torch.equal(a.transition, b.transition) and torch.equal(a.cost, b.cost)
    assert not torch.equal(a.transition, c.transition) and not torch.equal(a.reward, c.reward)


def test_random_mdp_small_rows_never_empty():
    # with S = 2 about a third of the masks come out empty and must be repaired
    for seed in range(20):
        m = random_mdp_model(2, 3, seed=seed, num_constraints=2)
        assert ((m.transition > 0).sum(-1) >= 1).all() and m.cost.shape == (2, 3, 2)
        torch.testing.assert_close(m.transition.sum(-1), torch.ones(2, 3))


# -- envs and registry -------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(BENCHMARKS))
@pytest.mark.parametrize("batch_size", [(), (4,)])
def test_benchmark_envs_pass_check_env_specs(name, batch_size):
    env = make(name, horizon=20, batch_size=batch_size)
    check_env_specs(env)
    td = env.rollout(5)
    assert td["next", "cost"].shape == (*batch_size, 5, 1)


def test_defaults_and_config_rebuild():
    for cls, name, alpha in [(RandomMDP, "random_mdp", -0.5), (ChainWalk, "chain_walk", 8.0),
                             (ThresholdMDP, "threshold_mdp", 0.0)]:
        env = make(name)
        assert type(env) is cls and env.thresholds.tolist() == [alpha] and env.config["name"] == name
        config = json.loads(json.dumps(env.config))
        again = make(config)
        assert again.config == env.config
        assert torch.equal(again.model.transition, env.model.transition)
        assert torch.equal(again.model.cost, env.model.cost)
    env = make("random_mdp", num_states=10, num_actions=2, seed=7, alpha=0.5)
    assert make(env.config).config["seed"] == 7 and env.thresholds.tolist() == [0.5]
    with pytest.raises(ValueError, match="unknown benchmark"):
        make("grid_world")


def test_env_seed_separates_model_and_sampling():
    a = RandomMDP(20, 3, seed=1, batch_size=(16,))
    b = RandomMDP(20, 3, seed=1, batch_size=(16,), env_seed=99)
    assert torch.equal(a.model.transition, b.model.transition)
    pol = lambda td: td.set("action", td["observation"] % 3)  # noqa: E731
    assert not torch.equal(a.rollout(20, pol)["next", "observation"], b.rollout(20, pol)["next", "observation"])
