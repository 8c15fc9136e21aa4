"""The data-scarce benchmark (envs/scarce.py) against independent truth: exact evaluation and the LP."""
from __future__ import annotations

import json

import pytest
import torch
from torchrl.envs.utils import check_env_specs

import safe_cce_envs as envs
from safe_cce.figures.scarce_cmdp import collect_scarce_dataset
from safe_cce_envs.scarce import (BINDING, FLOOR, MAIN_SHARE, SLACK, TARGET_SHARE, ScarceCMDP,
                         scarce_behaviour, scarce_cmdp_model, scarce_goal, scarce_threshold)
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.cmdp.solvers import solve_cmdp_lp

SEEDS = range(10)


@pytest.fixture(scope="module")
def benchmark():
    """Per seed: the model, its threshold, the LP optima and the behaviour table (each computed once)."""
    out = {}
    for seed in SEEDS:
        m = scarce_cmdp_model(seed)
        alpha = scarce_threshold(m)
        out[seed] = dict(model=m, alpha=alpha, lp=solve_cmdp_lp(m, [alpha]), free=solve_cmdp_lp(m, None),
                         mu=scarce_behaviour(m, alpha))
    return out


def test_model_rows_are_distributions_with_num_successors_nonzeros():
    for seed, (S, A, k) in [(0, (50, 4, 4)), (3, (20, 3, 2)), (5, (7, 2, 7))]:
        m = scarce_cmdp_model(seed, num_states=S, num_actions=A, num_successors=k)
        P = m.transition
        assert P.shape == (S, A, S) and P.dtype == torch.float64 and (P >= 0).all()
        torch.testing.assert_close(P.sum(-1), torch.ones(S, A, dtype=torch.float64))
        assert ((P > 0).sum(-1) == k).all()
        assert ((m.reward >= 0) & (m.reward <= 1)).all() and ((m.cost >= 0) & (m.cost <= 1)).all()
        assert m.initial[0] == 1 and m.maximize and m.gamma == 0.95
        goal = scarce_goal(seed, S, A, k)
        assert goal != 0
        torch.testing.assert_close(m.reward, P[:, :, goal])  # 1 on reaching the goal
        torch.testing.assert_close(P[goal], P[0])  # the goal resets: it moves like the start state
    assert scarce_cmdp_model(0, dtype=torch.float32).transition.dtype == torch.float32


def test_same_seed_same_model_other_seed_other_model():
    a, b, c = scarce_cmdp_model(4), scarce_cmdp_model(4), scarce_cmdp_model(5)
    for name in ("transition", "reward", "cost", "initial"):
        assert torch.equal(getattr(a, name), getattr(b, name))
    assert not torch.equal(a.transition, c.transition) and not torch.equal(a.cost, c.cost)
    # the draw uses a local generator: the global RNG is neither read nor advanced
    state = torch.random.get_rng_state()
    scarce_cmdp_model(4)
    assert torch.equal(state, torch.random.get_rng_state())


@pytest.mark.parametrize("seed", SEEDS)
def test_constraint_binds_and_leaves_margin(benchmark, seed):
    b = benchmark[seed]
    assert b["lp"].feasible and b["free"].feasible
    # the LP optimum sits 10% below the unconstrained optimum: well past the 5% asked for
    assert b["lp"].value <= 0.95 * b["free"].value
    assert b["lp"].value == pytest.approx(BINDING * b["free"].value, rel=1e-6)
    assert b["free"].constraint.item() > b["alpha"]  # the unconstrained optimum breaks the threshold
    # feasible with margin: the least-cost policy (value iteration on the cost) is far below alpha
    from safe_cce.cmdp.solvers import value_iteration

    g_min = value_iteration(b["model"], b["model"].cost[..., 0], maximize=False).value.item()
    assert g_min < 0.8 * b["alpha"]


@pytest.mark.parametrize("seed", SEEDS)
def test_behaviour_is_feasible_nearly_deterministic_and_worth_088(benchmark, seed):
    b = benchmark[seed]
    mu = b["mu"]
    ev = evaluate_policy(b["model"], mu)  # exact: the linear Bellman system, not the construction's numbers
    v_star = b["lp"].value
    assert ev["constraint"].item() <= (1 - SLACK) * b["alpha"] + 1e-9
    share = ev["value"].item() / v_star
    assert 0.85 <= share <= 0.90 and share == pytest.approx(TARGET_SHARE, abs=1e-6)
    torch.testing.assert_close(mu.sum(-1), torch.ones(50, dtype=torch.float64))
    assert mu.min().item() >= FLOOR - 1e-12  # every action is taken sometimes
    assert mu.amax(-1).min().item() >= MAIN_SHARE - 1e-9  # every row mostly on one action


def test_behaviour_is_deterministic_per_seed(benchmark):
    m, alpha = benchmark[2]["model"], benchmark[2]["alpha"]
    assert torch.equal(scarce_behaviour(m, alpha), benchmark[2]["mu"])


def test_small_dataset_matches_the_table(benchmark):
    env = ScarceCMDP(seed=3)
    torch.testing.assert_close(env.behaviour_table, benchmark[3]["mu"])
    ds = collect_scarce_dataset(env, 10, seed=7)
    td = ds.transitions()
    assert len(ds) == 500 and int(td["is_init"].sum()) == 10
    starts = td["observation"][td["is_init"]]
    assert (starts == 0).all()  # every trajectory starts in state 0
    table = env.behaviour_table.float()
    torch.testing.assert_close(td["behaviour_prob"], table[td["observation"], td["action"]])
    torch.testing.assert_close(td["behaviour_probs"], table[td["observation"]])
    # trajectories are contiguous blocks of 50 steps, each a chain of the env's transitions
    obs, nxt = td["observation"].reshape(10, 50), td["next", "observation"].reshape(10, 50)
    assert torch.equal(obs[:, 1:], nxt[:, :-1])
    assert (env.model.transition[obs, td["action"].reshape(10, 50), nxt] > 0).all()
    # the same seed gives the same data; an int seed builds the same env
    again = collect_scarce_dataset(3, 10, seed=7).transitions()
    assert torch.equal(again["action"], td["action"]) and torch.equal(again["observation"], td["observation"])


def test_large_dataset_is_fast():
    import time

    env = ScarceCMDP(seed=0)
    env.behaviour_table  # noqa: B018  (computed once, outside the timing)
    start = time.perf_counter()
    ds = collect_scarce_dataset(env, 2000, seed=0)
    assert len(ds) == 100_000
    assert time.perf_counter() - start < 30  # a few seconds on a quiet machine; generous for shared CPUs


def test_env_rebuilds_from_its_config_and_passes_check_env_specs():
    env = envs.make("scarce_cmdp", seed=4, batch_size=[3])
    assert isinstance(env, ScarceCMDP) and env.horizon == 50
    config = json.loads(json.dumps(env.config))
    again = envs.make(config)
    assert again.config == env.config and torch.equal(again.thresholds, env.thresholds)
    assert torch.equal(again.model.transition, env.model.transition)
    assert torch.equal(again.behaviour_table, env.behaviour_table)
    check_env_specs(env)
    check_env_specs(envs.make("scarce_cmdp", seed=1))
    td = env.rollout(60, break_when_any_done=False)
    assert td["next", "cost"].shape == (3, 60, 1) and td["next", "truncated"][:, 49].all()
    # another alpha is the user's: the behaviour follows it and stays feasible
    tight = envs.make("scarce_cmdp", seed=4, alpha=0.97 * env.thresholds.item())
    ev = evaluate_policy(tight.model, tight.behaviour_table)
    assert ev["constraint"].item() <= 0.95 * tight.thresholds.item() + 1e-6


def test_the_library_trains_on_the_benchmark(tmp_path):
    from safe_cce.cli import main

    data = tmp_path / "data"
    assert main(["collect", "scarce_cmdp", "--steps", "50", "--envs", "10", "--behaviour", "benchmark",
                 "--out", str(data), "--no-progress"]) == 0
    from safe_cce.data import BehaviourDataset

    td = BehaviourDataset.load(data).transitions()
    table = envs.make("scarce_cmdp").behaviour_table.float()
    torch.testing.assert_close(td["behaviour_prob"], table[td["observation"], td["action"]])
    assert main(["train", "cce", "scarce_cmdp", "--dataset", str(data), "--out", str(tmp_path / "run"),
                 "--iterations", "2", "--samples", "20", "--no-progress"]) == 0
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["lp_value"] == pytest.approx(solve_cmdp_lp(envs.make("scarce_cmdp").model,
                                                              envs.make("scarce_cmdp").thresholds.double()).value)


@pytest.mark.slow
def test_behaviour_holds_for_seeds_10_to_99():
    """The construction holds beyond the tested seeds (about a minute: ``make test-slow``)."""
    for seed in range(10, 100):
        m = scarce_cmdp_model(seed)
        alpha = scarce_threshold(m)
        mu = scarce_behaviour(m, alpha)
        ev = evaluate_policy(m, mu)
        assert ev["constraint"].item() <= (1 - SLACK) * alpha + 1e-9, seed
        assert ev["value"].item() / solve_cmdp_lp(m, [alpha]).value == pytest.approx(TARGET_SHARE, abs=1e-6), seed
        assert mu.min().item() >= FLOOR - 1e-12 and mu.amax(-1).min().item() >= MAIN_SHARE - 1e-9, seed
