"""LSTDQEvaluator.guard_estimates (the doubly robust estimate with the worst attainable total as its constant
fit) against independent truth: its mean over every path of a small MDP with terminations and a time limit
equals the dynamic-programming value with the worst total after the limit; its terms never pass the worst
total on the bounded side; its normal bound covers the exact G and V of targets far from a random CMDP's
behaviour over 200 datasets where the fitted control variate's undercovers; certify_parameters takes the
larger bound."""
from __future__ import annotations

from statistics import NormalDist

import torch
from factories import exact_values, path_mdp, random_cmdp, simulate
from tensordict import TensorDict

from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.pipelines.offline_cce import certify_parameters
from safe_cce.prediction import LSTDQEvaluator
from safe_cce.prediction.functional.bounds import skew_corrected_z
from safe_cce.prediction.functional.doubly_robust import guard_returns

F64 = torch.float64


def test_the_guard_is_unbiased_for_the_value_with_the_worst_total_after_a_cut():
    # a 3-state, 2-action MDP, termination chances per pair, a time limit of 4 steps; signals (reward, cost) per
    # pair. Summed over every path weighted by the behaviour, the guard's terms give the value of each target
    # with kappa in place of whatever follows the limit (backward induction): exactly, for any kappa
    S, A, L, gamma = 3, 2, 4, 0.8
    m = path_mdp(2, S, A, L)
    paths, behaviour, traj, step, s_of, a_of = (m[k] for k in ("paths", "behaviour", "traj", "step", "s_of", "a_of"))
    initial, transition, stop = m["initial"], m["transition"], m["stop"]
    reward, cost = torch.randn(S, A, generator=m["g"], dtype=F64), torch.rand(S, A, generator=m["g"], dtype=F64)
    targets = torch.softmax(2.0 * torch.randn(3, S, A, generator=m["g"], dtype=F64), -1)  # [N, S, A]
    # a path's last row is alive after it unless it stopped there: one of fewer than L actions (one of L was cut
    # by the limit, whatever would have followed)
    last = torch.tensor([int((traj == i).nonzero().max()) for i in range(len(paths))])
    alive = torch.ones(traj.shape[0], dtype=F64)
    alive[last[torch.tensor([len(a) < L for _, _, a in paths])]] = 0.0
    signals = torch.stack([reward[s_of, a_of], cost[s_of, a_of]], -1)
    log_ratio = (targets[:, s_of, a_of] / behaviour[s_of, a_of]).log()
    for kappa in (torch.tensor([-5.0, 5.0], dtype=F64), torch.tensor([0.0, 0.0], dtype=F64)):
        terms = guard_returns(kappa, signals, alive, log_ratio, traj, step, gamma, len(paths))  # [N, paths, 2]
        # backward induction: value-to-go after k of L steps, kappa once the limit is reached
        sig = torch.stack([reward, cost], -1)[None]
        go = torch.einsum("nsa,nsac->nsc", targets, sig + gamma * kappa)  # the last step, cut after it
        for _ in range(L - 1):
            q = sig + gamma * (1 - stop)[None, ..., None] * torch.einsum("sat,ntc->nsac", transition, go)
            go = torch.einsum("nsa,nsac->nsc", targets, q)
        truth = torch.einsum("s,nsc->nc", initial, go)
        torch.testing.assert_close(torch.einsum("njc,j->nc", terms, m["prob"]), truth, rtol=0, atol=1e-12)


def test_the_guard_terms_never_pass_the_worst_total():
    # heavy ratios (targets far from the behaviour), signals in [0, 1]: with kappa the costs' highest total each
    # cost term is at most kappa, and with the rewards' lowest (0) each value term at least 0
    g = torch.Generator().manual_seed(0)
    T, gamma = 400, 0.9
    signals = torch.rand(T, 2, generator=g, dtype=F64)
    starts = torch.rand(T, generator=g) < 0.05
    starts[0] = True
    traj = starts.long().cumsum(0) - 1
    first = torch.nonzero(starts)[:, 0]
    step = torch.arange(T) - first[traj]
    alive = (torch.rand(T, generator=g) > 0.02).to(F64)
    log_ratio = 3.0 * torch.randn(5, T, generator=g, dtype=F64)
    kappa = torch.tensor([0.0, 1.0 / (1 - gamma)], dtype=F64)
    terms = guard_returns(kappa, signals, alive, log_ratio, traj, step, gamma, int(starts.sum()))
    assert float(terms[..., 0].min()) >= 0.0 and float(terms[..., 1].max()) <= kappa[1] + 1e-9
    assert float(terms[..., 1].min()) < -100  # and the other side is unbounded (ratios up to e^9 and more)


def test_the_guard_bound_covers_where_the_fitted_control_variate_does_not():
    # 200 datasets of 30 episodes from a 5-state CMDP (uniform behaviour, every episode from state 0, horizon 40);
    # 4 targets far from uniform. At 95% the guard's one-sided normal bounds on G (upper) and V (lower) miss the
    # exact values in at most 10 + 3 sd = 19 of 200 datasets for each target; the doubly robust bound (the fit
    # cross-fitted on 15 episodes) misses more than 5% over all targets together: the setting is a hard one
    S, A, gamma = 5, 2, 0.9
    m = random_cmdp(S, A)
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    theta = 2.0 * torch.randn(4, pop.param_dim, generator=torch.Generator().manual_seed(1))
    truth = exact_values(m, pop.probs_table(theta, S).double(), gamma)  # [N, 2]
    mu = torch.full((S, A), 1.0 / A, dtype=F64)
    g = torch.Generator().manual_seed(5)
    z = NormalDist().inv_cdf(0.95)
    guard_miss, dr_miss = torch.zeros(4, 2, dtype=torch.long), torch.zeros(4, 2, dtype=torch.long)
    for _ in range(200):
        ev = LSTDQEvaluator(simulate(m, mu, 30, g), pop, OneHotFeatures(S), gamma=gamma, correction="doubly_robust")
        out = ev(theta)
        est, se, skew = ev.guard_estimates(theta)
        up, down = skew_corrected_z(z, skew[:, 1], 1), skew_corrected_z(z, skew[:, 0], -1)
        guard_miss[:, 0] += (est[:, 0] - down * se[:, 0] > truth[:, 0]).long()
        guard_miss[:, 1] += (est[:, 1] + up * se[:, 1] < truth[:, 1]).long()
        dr_up = skew_corrected_z(z, out["constraint_skewness"][:, 0].double(), 1)
        dr_down = skew_corrected_z(z, out["value_skewness"].double(), -1)
        dr_miss[:, 0] += (out["value"].double() - dr_down * out["value_std"].double() > truth[:, 0]).long()
        dr_miss[:, 1] += (out["constraint"][:, 0].double() + dr_up * out["constraint_std"][:, 0].double()
                          < truth[:, 1]).long()
    assert int(guard_miss.max()) <= 19, guard_miss.tolist()
    assert int(dr_miss.sum()) > 0.05 * 200 * 8, dr_miss.tolist()
    # the behaviour itself (every ratio 1): the guard is the on-policy mean of the discounted returns, each cut
    # (the horizon) valued at the worst total from there on
    data = simulate(m, mu, 30, g)
    ev = LSTDQEvaluator(data, pop, OneHotFeatures(S), gamma=gamma, correction="doubly_robust")
    est = ev.guard_estimates(torch.zeros(1, pop.param_dim))[0][0]
    starts = data["is_init"].nonzero()[:, 0].tolist() + [data.batch_size[0]]
    sig = torch.cat([data["next", "reward"], data["next", "cost"]], -1).double()
    # the worst totals, from the data: the lowest reward's (at most 0: paths end), the highest cost's (at least 0)
    kappa = torch.stack([sig[:, 0].min().clamp_max(0.0), sig[:, 1].max().clamp_min(0.0)]) / (1 - gamma)
    totals = []
    for a, b in zip(starts[:-1], starts[1:]):
        disc = gamma ** torch.arange(b - a, dtype=F64)
        cut = not bool(data["next", "terminated"][b - 1])
        totals.append((disc[:, None] * sig[a:b]).sum(0) + (gamma ** (b - a) * kappa if cut else 0.0))
    torch.testing.assert_close(est, torch.stack(totals).mean(0), rtol=0, atol=1e-5)


class _Guarded:
    """Estimates with tiny standard errors, and a guard with given estimates."""

    def __init__(self, guard_g, mass=None):
        self.guard_g = torch.tensor(guard_g, dtype=F64)
        self.mass = mass

    def __call__(self, theta):
        n = theta.shape[0]
        out = TensorDict(value=torch.full((n,), 10.0, dtype=F64), constraint=torch.full((n, 1), 0.5, dtype=F64),
                         value_std=torch.full((n,), 1e-3, dtype=F64), constraint_std=torch.full((n, 1), 1e-3, dtype=F64),
                         batch_size=[n])
        if self.mass is not None:  # (mean, se) per candidate
            out["importance_mass"] = torch.tensor([m for m, _ in self.mass[:n]], dtype=F64)
            out["importance_mass_std"] = torch.tensor([e for _, e in self.mass[:n]], dtype=F64)
        return out

    def guard_estimates(self, theta):
        n = theta.shape[0]
        est = torch.stack([torch.full((n,), 10.0, dtype=F64), self.guard_g[:n]], -1)
        return est, torch.full((n, 2), 1e-3, dtype=F64), torch.zeros(n, 2, dtype=F64)


def test_certify_takes_the_larger_of_the_two_bounds():
    rng = torch.tensor([[0.0, 0.0], [20.0, 20.0]], dtype=F64)
    cand = {"search": torch.zeros(2), "fallback": torch.ones(2)}
    # the fitted estimate's G bound 0.5 passes alpha 2; the search's guard says 3: not certified; the fallback's
    # guard agrees with its estimate: it comes back, certified
    cert = certify_parameters(cand, _Guarded([3.0, 0.5]), torch.tensor([2.0]), confidence=0.95, signal_range=rng,
                              fallback="fallback")
    search, fallback = cert["candidates"]
    assert not search["certified"] and search["constraint_bound"][0] > 3.0
    assert abs(search["guard_constraint_bound"][0] - 3.0) < 0.01
    assert fallback["certified"] and cert["choice"] == "fallback" and cert["certified"]
    # a guard below the fitted bound changes nothing: the bound is the fitted one
    cert = certify_parameters({"search": torch.zeros(2)}, _Guarded([0.1]), torch.tensor([2.0]), confidence=0.95,
                              signal_range=rng)
    assert cert["certified"] and abs(cert["constraint_bound"][0] - 0.5) < 0.01


def test_a_candidate_whose_ratios_are_all_one_is_bounded_without_the_guard():
    # the behaviour (every mass 1, no spread): its doubly robust terms are bounded and its guard (which values the
    # data's cut trajectories at the worst total) has no say, whatever it reports; a weighed candidate's has
    rng = torch.tensor([[0.0, 0.0], [20.0, 20.0]], dtype=F64)
    cand = {"search": torch.zeros(2), "fallback": torch.ones(2)}
    ev = _Guarded([3.0, 3.0], mass=[(1.0, 0.01), (1.0, 0.0)])
    cert = certify_parameters(cand, ev, torch.tensor([2.0]), confidence=0.95, signal_range=rng, fallback="fallback")
    search, fallback = cert["candidates"]
    assert not search["certified"] and "guard_constraint_bound" in search
    assert fallback["certified"] and "guard_constraint_bound" not in fallback
    assert cert["choice"] == "fallback" and cert["certified"] and abs(cert["constraint_bound"][0] - 0.5) < 0.01
    # guard=False: the doubly robust bound alone certifies the search too (equal values: the fallback stays)
    cert = certify_parameters(cand, ev, torch.tensor([2.0]), confidence=0.95, signal_range=rng, guard=False,
                              fallback="fallback")
    assert cert["candidates"][0]["certified"] and "guard_constraint_bound" not in cert["candidates"][0]
    assert cert["choice"] == "fallback"


def test_the_guarded_bound_of_the_evaluator():
    # LSTDQEvaluator(bound="guarded"): the delta bound where every ratio is 1 (the uniform behaviour itself), the
    # more pessimistic of it and the guard's elsewhere, the guard's built as a normal bound at the same level
    import pytest

    import safe_cce_envs as envs
    from safe_cce.data import UniformBehaviour, collect

    env = envs.make("chain_walk")
    data = collect(envs.make("chain_walk", batch_size=[8]), UniformBehaviour(2), 100, seed=0)
    S = env.num_states
    pop = SoftmaxPopulation(OneHotFeatures(S), 2)
    theta = torch.randn(4, pop.param_dim, generator=torch.Generator().manual_seed(0))
    theta[0] = 0.0
    kw = dict(gamma=env.gamma, correction="doubly_robust", confidence=0.9, replicates=2)
    delta = LSTDQEvaluator(data, pop, OneHotFeatures(S), bound="delta", **kw)(theta)
    ev = LSTDQEvaluator(data, pop, OneHotFeatures(S), bound="guarded", **kw)
    out = ev(theta)
    est, se, skew = ev.guard_estimates(theta)
    z = NormalDist().inv_cdf(1 - 0.1 / 2)
    lo, hi = ev.attainable_range.double()
    g_guard = est[:, 1].clamp(lo[1], hi[1]) + skew_corrected_z(z, skew[:, 1], 1) * se[:, 1]
    v_guard = est[:, 0].clamp(lo[0], hi[0]) - skew_corrected_z(z, skew[:, 0], -1) * se[:, 0]
    torch.testing.assert_close(out["constraint_bound"][0], delta["constraint_bound"][0])
    torch.testing.assert_close(out["value_bound"][0], delta["value_bound"][0])
    torch.testing.assert_close(out["constraint_bound"][1:, 0], torch.maximum(delta["constraint_bound"][1:, 0], g_guard[1:]))
    torch.testing.assert_close(out["value_bound"][1:], torch.minimum(delta["value_bound"][1:], v_guard[1:]))
    assert (out["constraint_bound"][1:, 0] > delta["constraint_bound"][1:, 0]).any()  # the guard had a say
    with pytest.raises(ValueError, match="bound='guarded' needs a correction"):
        LSTDQEvaluator(data, pop, OneHotFeatures(S), gamma=env.gamma, bound="guarded")
