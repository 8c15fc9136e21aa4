"""Value iteration and the CMDP linear program against exact facts and brute force."""
from __future__ import annotations

import itertools
import math

import pytest
import torch

from safe_cce.cmdp.model import CMDPModel
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.cmdp.solvers import LPResult, policy_from_occupation, solve_cmdp_lp, value_iteration


def _random_model(S: int, A: int, K: int, gamma: float, seed: int, density: float = 1.0) -> CMDPModel:
    g = torch.Generator().manual_seed(seed)
    P = torch.rand(S, A, S, generator=g, dtype=torch.float64)
    if density < 1.0:
        P = P * (torch.rand(S, A, S, generator=g, dtype=torch.float64) < density)
        P[..., 0] += 1e-3  # keep every row non-empty
    P = P / P.sum(-1, keepdim=True)
    R = torch.randn(S, A, generator=g, dtype=torch.float64)
    C = torch.randn(S, A, K, generator=g, dtype=torch.float64)
    beta = torch.zeros(S, dtype=torch.float64)
    beta[0] = 1.0
    return CMDPModel(P, R, C, beta, gamma)


def _threshold_mdp() -> CMDPModel:
    """Paper Table 2: next state 100a + (s mod 100); (reward, cost) by block of s."""
    S, A = 400, 4
    s = torch.arange(S)
    P = torch.zeros(S, A, S, dtype=torch.float64)
    for a in range(A):
        P[s, a, 100 * a + s % 100] = 1.0
    block = s // 100
    R = torch.tensor([10.0, 3.0, 0.0, -3.0], dtype=torch.float64)[block].unsqueeze(1).expand(S, A).clone()
    C = torch.tensor([5.0, -1.0, -4.0, -8.0], dtype=torch.float64)[block].unsqueeze(1).expand(S, A).clone()
    beta = torch.zeros(S, dtype=torch.float64)
    beta[0] = 1.0
    return CMDPModel(P, R, C.unsqueeze(-1), beta, 0.9)


def _random_policies(n: int, S: int, A: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.softmax(3 * torch.randn(n, S, A, generator=g, dtype=torch.float64), -1)


# ---------------------------------------------------------------- value iteration


@pytest.mark.parametrize("maximize", [True, False])
def test_value_iteration_matches_brute_force(maximize):
    m = _random_model(4, 3, 1, 0.9, seed=0)
    vi = value_iteration(m, maximize=maximize)
    assert vi.converged and vi.iterations > 1
    assert ((vi.policy == 0) | (vi.policy == 1)).all() and (vi.policy.sum(-1) == 1).all()
    # Enumerate all 3^4 deterministic policies: the optimum is attained by one of them, in every state.
    acts = torch.tensor(list(itertools.product(range(3), repeat=4)))
    table = torch.nn.functional.one_hot(acts, 3).double()
    U = evaluate_policy(m, table)["state_value"]
    best = U.amax(0) if maximize else U.amin(0)
    torch.testing.assert_close(vi.state_value, best, rtol=0, atol=1e-9)
    # The greedy policy achieves those values, and q is consistent with them.
    torch.testing.assert_close(evaluate_policy(m, vi.policy)["state_value"], best, rtol=0, atol=1e-9)
    reduced = vi.q.amax(-1) if maximize else vi.q.amin(-1)
    torch.testing.assert_close(reduced, vi.state_value, rtol=0, atol=1e-9)
    assert vi["value"].item() == pytest.approx(best[0].item(), abs=1e-9)


def test_value_iteration_signal_and_default_direction():
    m = _threshold_mdp()
    # Default direction is model.maximize; on the reward the optimum stays in block 0: 10/(1-0.9).
    assert value_iteration(m).value.item() == pytest.approx(100.0, abs=1e-8)
    # MinConstr: from state 0 pay 5 then -8 forever; MaxConstr stays in block 0: 5/(1-0.9).
    g_min = value_iteration(m, m.cost[..., 0], maximize=False)
    g_max = value_iteration(m, m.cost[..., 0], maximize=True)
    assert g_min.value.item() == pytest.approx(5 + 0.9 * -8 / 0.1, abs=1e-8)
    assert g_max.value.item() == pytest.approx(50.0, abs=1e-8)
    with pytest.raises(ValueError, match=r"\[S, A\]"):
        value_iteration(m, m.cost)


def test_value_iteration_warns_without_convergence():
    m = _random_model(3, 2, 1, 0.99, seed=1)
    with pytest.warns(RuntimeWarning, match="did not reach"):
        vi = value_iteration(m, max_iter=3)
    assert not vi.converged and vi.iterations == 3


# ---------------------------------------------------------------- LP: threshold MDP facts


def test_threshold_mdp_lp_optimum():
    m = _threshold_mdp()
    lp = solve_cmdp_lp(m, [0.0])
    assert isinstance(lp, LPResult)
    assert lp.status == "optimal" and lp.feasible
    assert lp.value == pytest.approx(50.0, abs=1e-7)
    assert lp.constraint.shape == (1,) and lp.constraint[0].item() == pytest.approx(0.0, abs=1e-7)
    assert lp.policy.shape == (400, 4) and lp.occupation.shape == (400, 4)
    torch.testing.assert_close(lp.policy.sum(-1), torch.ones(400, dtype=torch.float64))
    # The randomized policy, evaluated exactly, reproduces the LP's numbers.
    ev = evaluate_policy(m, lp.policy)
    assert ev["value"].item() == pytest.approx(50.0, abs=1e-6)
    assert ev["constraint"][0].item() == pytest.approx(0.0, abs=1e-6)
    # The binding constraint has price 1: block 3 trades one unit of reward per unit of cost.
    assert lp.multipliers[0].item() == pytest.approx(1.0, abs=1e-6)
    # The paper's reported policy (always action 1: stay in states 100-199) gets 10 + 0.9*3/0.1.
    stay1 = torch.zeros(400, 4, dtype=torch.float64)
    stay1[:, 1] = 1.0
    ev1 = evaluate_policy(m, stay1)
    assert ev1["value"].item() == pytest.approx(37.0, abs=1e-9)
    assert ev1["constraint"][0].item() == pytest.approx(5 + 0.9 * -1 / 0.1, abs=1e-9)
    assert lp.value > ev1["value"].item() + 10


# ---------------------------------------------------------------- LP on random models


@pytest.mark.parametrize("maximize", [True, False])
def test_unconstrained_lp_equals_value_iteration(maximize):
    m = _random_model(12, 3, 1, 0.9, seed=2)
    vi = value_iteration(m, maximize=maximize)
    for th in (None, [math.inf]):
        lp = solve_cmdp_lp(m, th, maximize=maximize)
        assert lp.status == "optimal"
        assert lp.value == pytest.approx(vi.value.item(), abs=1e-7)
        assert lp.multipliers[0].item() == 0.0
        assert evaluate_policy(m, lp.policy)["value"].item() == pytest.approx(vi.value.item(), abs=1e-6)


def test_lp_beats_every_feasible_random_policy():
    m = _random_model(10, 3, 1, 0.9, seed=3)
    pis = _random_policies(64, 10, 3, seed=4)
    ev = evaluate_policy(m, pis)
    alpha = ev["constraint"][:, 0].median().item()
    feasible = ev["constraint"][:, 0] <= alpha
    lp = solve_cmdp_lp(m, [alpha])
    assert lp.feasible
    assert lp.constraint[0].item() <= alpha + 1e-7
    assert (ev["value"][feasible] <= lp.value + 1e-7).all()
    lp_ev = evaluate_policy(m, lp.policy)
    assert lp_ev["value"].item() == pytest.approx(lp.value, abs=1e-6)
    assert lp_ev["constraint"][0].item() == pytest.approx(lp.constraint[0].item(), abs=1e-6)
    # The constraint binds here, so the constrained optimum is below the unconstrained one.
    assert lp.value < value_iteration(m).value.item() - 1e-6


def test_infeasible_and_boundary_thresholds():
    m = _random_model(10, 3, 1, 0.9, seed=5)
    g_min = value_iteration(m, m.cost[..., 0], maximize=False).value.item()
    bad = solve_cmdp_lp(m, [g_min - 0.1])
    assert bad.status == "infeasible" and not bad.feasible
    assert math.isnan(bad.value) and bad.policy is None and bad.occupation is None
    # Just above the minimum it is feasible and the policy must (nearly) minimise the cost.
    ok = solve_cmdp_lp(m, [g_min + 1e-6])
    assert ok.feasible
    assert evaluate_policy(m, ok.policy)["constraint"][0].item() <= g_min + 1e-5
    # strict_margin tightens the threshold past the minimum: infeasible again.
    assert solve_cmdp_lp(m, [g_min + 1e-6], strict_margin=0.01).status == "infeasible"


def test_a_threshold_far_below_every_policy_is_infeasible_with_the_least_excess():
    """The random MDP at alpha = -3 (G >= -1.785 for every policy): HiGHS ends with model status Unknown;
    the phase-one LP says infeasible, by the minimum of G (value iteration on the cost) minus alpha."""
    import safe_cce_envs as envs
    from safe_cce.cmdp.solvers import _least_violation  # noqa: F401 (the phase one this test reaches)

    m = envs.make("random_mdp").model
    g_min = value_iteration(m, m.cost[..., 0], maximize=False).value.item()
    bad = solve_cmdp_lp(m, [-3.0])
    assert bad.status == "infeasible" and not bad.feasible and math.isnan(bad.value)
    excess = float(bad.message.split("alpha is ")[1].split(" ")[0])
    assert excess == pytest.approx(g_min + 3.0, rel=1e-5)


def test_two_constraints():
    m = _random_model(10, 3, 2, 0.9, seed=6)
    pis = _random_policies(64, 10, 3, seed=7)
    ev = evaluate_policy(m, pis)
    alpha = ev["constraint"].quantile(0.6, dim=0)
    lp = solve_cmdp_lp(m, alpha)
    assert lp.feasible and lp.constraint.shape == (2,) and lp.multipliers.shape == (2,)
    assert (lp.constraint <= alpha + 1e-7).all()
    feasible = (ev["constraint"] <= alpha).all(-1)
    assert feasible.any()
    assert (ev["value"][feasible] <= lp.value + 1e-7).all()
    lp_ev = evaluate_policy(m, lp.policy)
    assert lp_ev["value"].item() == pytest.approx(lp.value, abs=1e-6)
    torch.testing.assert_close(lp_ev["constraint"], lp.constraint, rtol=0, atol=1e-6)
    # Dropping a constraint (inf threshold) can only help.
    one = solve_cmdp_lp(m, [alpha[0].item(), math.inf])
    assert one.value >= lp.value - 1e-9


def test_minimising_objective_is_negated_maximum():
    m = _random_model(10, 3, 1, 0.9, seed=8)
    alpha = evaluate_policy(m, _random_policies(32, 10, 3, seed=9))["constraint"][:, 0].median().item()
    lo = solve_cmdp_lp(m, [alpha], maximize=False)
    neg = CMDPModel(m.transition, -m.reward, m.cost, m.initial, m.gamma)
    hi = solve_cmdp_lp(neg, [alpha], maximize=True)
    assert lo.feasible and hi.feasible
    assert lo.value == pytest.approx(-hi.value, abs=1e-7)
    # Default direction follows model.maximize.
    m_min = CMDPModel(m.transition, m.reward, m.cost, m.initial, m.gamma, maximize=False)
    assert solve_cmdp_lp(m_min, [alpha]).value == pytest.approx(lo.value, abs=1e-9)
    assert lo.value < solve_cmdp_lp(m, [alpha]).value


def test_initial_override():
    m = _threshold_mdp()
    # From state 300 (block 3) the unconstrained optimum pays -3 then goes to block 0: -3 + 0.9*100.
    lp = solve_cmdp_lp(m, None, initial=300)
    assert lp.value == pytest.approx(-3 + 0.9 * 100, abs=1e-7)


@pytest.mark.parametrize("S, A, density", [(200, 5, 0.5), (450, 2, 0.01), (400, 4, 0.01)])
def test_lp_at_benchmark_sizes(S, A, density):
    m = _random_model(S, A, 1, 0.9, seed=10, density=density)
    g_min = value_iteration(m, m.cost[..., 0], maximize=False).value.item()
    g_max = value_iteration(m, m.cost[..., 0], maximize=True).value.item()
    lp = solve_cmdp_lp(m, [(g_min + g_max) / 2])
    assert lp.feasible
    assert evaluate_policy(m, lp.policy)["value"].item() == pytest.approx(lp.value, abs=1e-5)


# ---------------------------------------------------------------- inputs and helpers


def test_threshold_validation():
    m = _random_model(5, 2, 2, 0.9, seed=11)
    with pytest.raises(ValueError, match="expected K=2"):
        solve_cmdp_lp(m, [0.0])
    with pytest.raises(ValueError, match="expected K=2"):
        solve_cmdp_lp(m, [0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="finite"):
        solve_cmdp_lp(m, [float("nan"), 0.0])
    with pytest.raises(ValueError, match="finite"):
        solve_cmdp_lp(m, [-math.inf, 0.0])
    with pytest.raises(ValueError, match="strict_margin"):
        solve_cmdp_lp(m, [0.0, 0.0], strict_margin=-1.0)
    # A scalar is accepted for K = 1.
    m1 = _random_model(5, 2, 1, 0.9, seed=12)
    assert solve_cmdp_lp(m1, 100.0).feasible


def test_policy_from_occupation():
    occ = torch.tensor([[[2.0, 0.0, 2.0], [0.0, 0.0, 0.0]], [[-1e-18, 1.0, 0.0], [3.0, 1.0, 0.0]]])
    pi = policy_from_occupation(occ)
    torch.testing.assert_close(pi[0, 0], torch.tensor([0.5, 0.0, 0.5]))
    torch.testing.assert_close(pi[0, 1], torch.full((3,), 1 / 3))
    torch.testing.assert_close(pi[1, 0], torch.tensor([0.0, 1.0, 0.0]))
    torch.testing.assert_close(pi[1, 1], torch.tensor([0.75, 0.25, 0.0]))


def test_the_share_of_the_optimum_orders_policies_when_every_value_is_negative():
    """V / V* with V* < 0 rises as V falls (CliffWalking-v1: -23.44 against -10.41 read as 2.25); the share is
    then (V - V_min) / (V* - V_min), V_min the unconstrained worst (value iteration), and V / V* where V* > 0."""
    from safe_cce.cmdp.report import optimum_reference, policy_report

    m = _random_model(6, 3, 1, 0.9, seed=3)
    negative = CMDPModel(m.transition, m.reward - 2.0, m.cost, m.initial, m.gamma)  # every reward < 0
    pis = _random_policies(20, 6, 3, seed=4)
    for model, ratio in ((m, True), (negative, False)):
        alpha = evaluate_policy(model, pis)["constraint"][:, 0].median().item()
        ref = optimum_reference(model, [alpha])
        v_star, v_min = ref["lp"].value, value_iteration(model, maximize=False).value.item()
        shares = []
        for pi in pis:
            rep = policy_report(model, pi, [alpha], ref, prefix="")
            expected = rep["exact_value"] / v_star if ratio else (rep["exact_value"] - v_min) / (v_star - v_min)
            assert rep["fraction_of_lp_optimum"] == pytest.approx(expected, rel=1e-9)
            shares.append((rep["exact_value"], rep["fraction_of_lp_optimum"]))
        values, fractions = map(torch.tensor, zip(*shares))
        order = values.argsort()
        assert (fractions[order].diff() >= -1e-12).all()  # a worse policy never scores more
