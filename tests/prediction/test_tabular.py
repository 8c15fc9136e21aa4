"""The tabular sufficient-statistics evaluator against independent truth.

Certainty equivalence is checked against exact evaluation of an empirical model counted here
from the raw transitions; TD(0) against the per-transition closed form written out here; both
against the true model as the data grow; pessimism, coverage, the delta-method standard error
(against the spread over independent datasets) and the statistics file.
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

import safe_cce_envs as envs
from safe_cce.cmdp.model import CMDPModel
from safe_cce.data.dataset import DatasetError, UniformBehaviour, collect
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction import TabularEvaluator, TabularStatistics

S, A = 12, 3


@pytest.fixture(scope="module")
def small():
    env = envs.RandomMDP(num_states=S, num_actions=A, batch_size=[100], horizon=20, initial_state=None, seed=4)
    model = env.model.to(dtype=torch.float64)
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    theta = torch.randn(6, pop.param_dim, generator=torch.Generator().manual_seed(0))
    return env, model, pop, theta


def _tables(pop, theta):
    pi = pop.log_probs(theta.double(), torch.arange(S)).exp()
    return pi / pi.sum(-1, keepdim=True)


def _counted_model(td, model: CMDPModel) -> CMDPModel:
    """The empirical model counted straight from the transitions (not from TabularStatistics)."""
    s, a, s2 = td["observation"], td["action"], td["next", "observation"]
    n = torch.zeros(S, A, S, dtype=torch.float64)
    sig = torch.zeros(S, A, 1 + model.num_constraints, dtype=torch.float64)
    for t in range(s.numel()):  # deliberately the plain loop
        n[s[t], a[t], s2[t]] += 1
        sig[s[t], a[t], 0] += float(td["next", "reward"][t, 0])
        sig[s[t], a[t], 1:] += td["next", "cost"][t].double()
    visits = n.sum(-1, keepdim=True)
    assert (visits > 0).all(), "the fixture's data must visit every pair"
    return CMDPModel(n / visits, sig[..., 0] / visits[..., 0], sig[..., 1:] / visits, model.initial, model.gamma,
                     maximize=model.maximize)


@pytest.mark.parametrize("solver", ["dense", "sparse", "banded"])
def test_certainty_equivalence_is_exact_evaluation_of_the_empirical_model(small, solver):
    env, model, pop, theta = small
    data = collect(env, UniformBehaviour(A), 20, seed=1)
    ev = TabularEvaluator(data, pop, gamma=model.gamma, num_states=S, initial=model.initial, maximize=False,
                          solver=solver)
    out = ev(theta)
    exact = evaluate_policy(_counted_model(data.transitions(), model), _tables(pop, theta))
    torch.testing.assert_close(out["value"], exact["value"], rtol=0, atol=1e-10)
    torch.testing.assert_close(out["constraint"], exact["constraint"], rtol=0, atol=1e-10)
    assert torch.allclose(out["coverage"], torch.ones(6, dtype=torch.float64))


def test_td0_equals_the_per_transition_closed_form(small):
    env, model, pop, theta = small
    data = collect(env, UniformBehaviour(A), 20, seed=2)
    td = data.transitions()
    out = TabularEvaluator(data, pop, gamma=model.gamma, num_states=S, initial=model.initial, estimator="td0",
                           maximize=False)(theta)
    # sum_t eta_t phi_t (phi_t - gamma phi_{t+1})^T x = sum_t eta_t phi_t r_t, one-hot phi
    pi = _tables(pop, theta)
    eta = pi[:, td["observation"], td["action"]] / td["behaviour_prob"].double()
    phi = torch.nn.functional.one_hot(td["observation"], S).double()
    nphi = torch.nn.functional.one_hot(td["next", "observation"], S).double()
    lhs = torch.einsum("nt,ti,tj->nij", eta, phi, phi - model.gamma * nphi)
    signals = torch.cat([td["next", "reward"], td["next", "cost"]], -1).double()
    x = torch.linalg.solve(lhs, torch.einsum("nt,ti,tc->nic", eta, phi, signals))
    ref = torch.einsum("s,nsc->nc", model.initial, x)
    torch.testing.assert_close(out["value"], ref[:, 0], rtol=0, atol=1e-10)
    torch.testing.assert_close(out["constraint"], ref[:, 1:], rtol=0, atol=1e-10)


def test_both_estimators_converge_to_the_exact_values(small):
    env, model, pop, theta = small
    truth = evaluate_policy(model, _tables(pop, theta))
    errors = {"certainty-equivalence": [], "td0": []}
    for n_envs in (50, 500, 5000):
        data = collect(envs.RandomMDP(num_states=S, num_actions=A, batch_size=[n_envs], horizon=20,
                                      initial_state=None, seed=4), UniformBehaviour(A), 20, seed=3)
        stats = TabularStatistics.from_dataset(data, S, A)
        for est in errors:
            out = TabularEvaluator(stats, pop, gamma=model.gamma, initial=model.initial, estimator=est,
                                   maximize=False)(theta)
            errors[est].append(float((out["constraint"][:, 0] - truth["constraint"][:, 0]).abs().max()))
    for est, err in errors.items():
        assert err[2] < err[0] / 3, (est, err)  # ~sqrt(100) = 10x less error for 100x the data
        assert err[2] < 0.05, (est, err)  # G spans about +-10 here; measured 0.010 (CE), 0.028 (td0)


def _two_state_data(action_in_state_0: int) -> TensorDict:
    """Hand-made data: state 0 takes only ``action_in_state_0`` (-> state 1), state 1 only action 0."""
    T = 4
    obs = torch.tensor([0, 1, 0, 1])
    act = torch.tensor([action_in_state_0, 0, action_in_state_0, 0])
    return TensorDict({
        "observation": obs, "action": act, "behaviour_prob": torch.full((T,), 0.5),
        "is_init": torch.tensor([True, False, True, False]),
        "next": TensorDict({"observation": torch.tensor([1, 1, 1, 1]), "reward": torch.tensor([[1.0], [2.0], [1.0], [2.0]]),
                            "cost": torch.tensor([[0.0], [0.5], [0.0], [0.5]]), "terminated": torch.zeros(T, 1, dtype=torch.bool),
                            "done": torch.zeros(T, 1, dtype=torch.bool), "truncated": torch.zeros(T, 1, dtype=torch.bool)},
                           batch_size=[T]),
    }, batch_size=[T])


def test_unvisited_pairs_are_pessimistic_and_td0_refuses_them():
    gamma = 0.5
    stats = TabularStatistics.from_dataset(_two_state_data(0), 2, 2)
    ev = TabularEvaluator(stats, None, gamma=gamma, initial=torch.tensor([1.0, 0.0]))
    # a policy taking the never-seen action 1 in state 0: worst observed reward 1 and cost 0.5, forever
    policy = torch.tensor([[[0.0, 1.0], [1.0, 0.0]]], dtype=torch.float64)
    out = ev.evaluate_tables(policy)
    assert float(out["value"][0]) == pytest.approx(1.0 / (1 - gamma))
    assert float(out["constraint"][0, 0]) == pytest.approx(0.5 / (1 - gamma))
    assert float(out["coverage"][0]) == pytest.approx(0.0)
    # the seen action: 0 -> 1 with (1, 0), then state 1 forever with (2, 0.5): hand-computed
    seen = ev.evaluate_tables(torch.tensor([[[1.0, 0.0], [1.0, 0.0]]], dtype=torch.float64))
    assert float(seen["value"][0]) == pytest.approx(1 + gamma * 2 / (1 - gamma))
    assert float(seen["constraint"][0, 0]) == pytest.approx(gamma * 0.5 / (1 - gamma))
    with pytest.raises(ValueError, match="td0 estimator needs coverage.*action 1 in state 0"):
        TabularEvaluator(stats, None, gamma=gamma, initial=torch.tensor([1.0, 0.0]), estimator="td0").evaluate_tables(policy)


def test_delta_method_std_matches_the_spread_over_independent_datasets(small):
    env, model, pop, theta = small
    estimates, stds = [], []
    for seed in range(60):
        data = collect(env, UniformBehaviour(A), 20, seed=100 + seed)
        out = TabularEvaluator(data, pop, gamma=model.gamma, num_states=S, initial=model.initial, maximize=False)(theta)
        estimates.append(torch.cat([out["value"][:, None], out["constraint"]], -1))
        stds.append(torch.cat([out["value_std"][:, None], out["constraint_std"]], -1))
    spread, predicted = torch.stack(estimates).std(0), torch.stack(stds).mean(0)
    ratio = predicted / spread
    # 60 datasets give the spread to ~10%; the first-order std is measured at 0.9-1.15 of it here
    assert ((ratio > 0.75) & (ratio < 1.35)).all(), ratio


def test_statistics_round_trip_merge_and_corruption(tmp_path, small):
    env, model, pop, theta = small
    a, b = (collect(env, UniformBehaviour(A), 20, seed=s) for s in (5, 6))
    sa, sb = TabularStatistics.from_dataset(a, S, A), TabularStatistics.from_dataset(b, S, A)
    both = TabularStatistics.from_dataset(torch.cat([a.transitions(), b.transitions()]), S, A)
    merged = sa.merge(sb)
    for name in ("index", "count", "inv_mu", "signal_sum", "signal_sq", "start_count"):
        torch.testing.assert_close(getattr(merged, name), getattr(both, name))
    path = sa.save(tmp_path / "stats")
    loaded = TabularStatistics.load(tmp_path / "stats")
    torch.testing.assert_close(loaded.signal_inv_mu, sa.signal_inv_mu, rtol=0, atol=0)
    assert loaded.num_transitions == len(a) == 2000
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DatasetError, match="corrupt"):
        TabularStatistics.load(path)
    with pytest.raises(DatasetError, match="no tabular statistics"):
        TabularStatistics.load(tmp_path / "missing")


def test_statistics_refuse_non_index_observations(small):
    env, *_ = small
    td = collect(env, UniformBehaviour(A), 5, seed=0).transitions()
    with pytest.raises(DatasetError, match=r"state indices \[T\] in \[0, 5\)"):
        TabularStatistics.from_dataset(td, 5, A)


def test_set_keys_renames_inputs_and_outputs(small):
    env, model, pop, theta = small
    ev = TabularEvaluator(collect(env, UniformBehaviour(A), 5, seed=0), pop, gamma=model.gamma, num_states=S,
                          initial=model.initial, maximize=False)
    ev.set_keys(theta="params", constraint="cost_return")
    assert ev.in_keys == ["params"] and "cost_return" in ev.out_keys and "constraint" not in ev.out_keys
    out = ev(TensorDict(params=theta, batch_size=[6]))
    assert out["cost_return"].shape == (6, 1) and "constraint" not in out.keys()
    with pytest.raises(ValueError, match="has no key 'cost'"):
        ev.set_keys(cost="c")
    with pytest.raises(KeyError, match="reads 'params'"):
        ev(TensorDict(theta=theta, batch_size=[6]))


def test_chain_walk_solvers_agree():
    """The chain's nearest-neighbour dynamics take the banded path under "auto": same numbers as dense LU."""
    env = envs.ChainWalk(batch_size=[400], horizon=10, seed=0)
    stats = TabularStatistics.from_dataset(collect(env, UniformBehaviour(2), 10, seed=0), 450, 2)
    pop = SoftmaxPopulation(OneHotFeatures(450), 2)
    theta = torch.randn(3, pop.param_dim, generator=torch.Generator().manual_seed(1))
    outs = {s: TabularEvaluator(stats, pop, gamma=env.gamma, initial=env.model.initial, solver=s)(theta)
            for s in ("auto", "dense", "sparse")}
    for s in ("auto", "sparse"):
        for key in ("value", "constraint", "value_std", "constraint_std"):
            torch.testing.assert_close(outs[s][key], outs["dense"][key], rtol=0, atol=1e-9)


def test_pipeline_statistics_follow_the_dataset_they_were_built_from(tmp_path):
    """A dataset rewritten in the same folder with as many transitions gets its own statistics."""
    from safe_cce.pipelines.config import FiniteCCEConfig
    from safe_cce.pipelines.finite_cce import build_finite_cce

    env = envs.ThresholdMDP(batch_size=[20], horizon=10)
    data = tmp_path / "data"
    collect(env, UniformBehaviour(4), 10, seed=0).save(data)
    first = build_finite_cce(FiniteCCEConfig(dataset=str(data)))["statistics"]  # all of it, held-out part too
    collect(env, UniformBehaviour(4), 10, seed=1).save(data)  # same size, other content
    second = build_finite_cce(FiniteCCEConfig(dataset=str(data)))["statistics"]
    fresh = TabularStatistics.from_dataset(collect(env, UniformBehaviour(4), 10, seed=1), 400, 4)
    assert first.num_transitions == second.num_transitions == 200
    torch.testing.assert_close(second.count, fresh.count)
    torch.testing.assert_close(second.signal_sum, fresh.signal_sum)
    assert len(list(data.glob("tabular_statistics-*.pt"))) == 2


def _terminating_data(visit_unsafe: bool):
    """Two states: (0, 0) -> 1, (0, 1) -> end, (1, a) -> end; every episode starts in 0.
    ``visit_unsafe=False`` leaves the pair (0, 1) out of the data."""
    rows = [(0, 0, 1, False), (1, 0, 1, True), (0, 0, 1, False), (1, 1, 1, True)]
    if visit_unsafe:
        rows.append((0, 1, 0, True))
    s, a, s2, end = (torch.tensor(x) for x in zip(*rows))
    T = len(rows)
    init = torch.tensor([x[0] == 0 for x in rows])
    return TensorDict({"observation": s, "action": a, "behaviour_prob": torch.full((T,), 0.5), "is_init": init,
                       "next": {"observation": s2, "reward": torch.ones(T, 1), "cost": torch.zeros(T, 1),
                                "terminated": end[:, None]}}, batch_size=[T])


def test_coverage_counts_termination_as_covered():
    """Episodes that terminate are no missing data: with every pair visited the coverage is 1 (it
    was (1 - gamma) times the occupancy before termination); with (0, 1) unvisited and
    pi(1|0) = p it is exactly 1 - p (the chain enters the unvisited pair once, at the start)."""
    gamma = 0.9
    p = torch.tensor([0.0, 0.3, 1.0], dtype=torch.float64)
    tables = torch.stack([torch.stack([torch.stack([1 - q, q]), torch.tensor([0.5, 0.5], dtype=torch.float64)])
                          for q in p])  # [3, S, A]
    full = TabularStatistics.from_dataset(_terminating_data(True), 2, 2)
    out = TabularEvaluator(full, None, gamma=gamma, initial=torch.tensor([1.0, 0.0])).evaluate_tables(tables)
    torch.testing.assert_close(out["coverage"], torch.ones(3, dtype=torch.float64))
    part = TabularStatistics.from_dataset(_terminating_data(False), 2, 2)
    out = TabularEvaluator(part, None, gamma=gamma, initial=torch.tensor([1.0, 0.0])).evaluate_tables(tables)
    torch.testing.assert_close(out["coverage"], 1 - p)
