"""The doubly robust correction (functional/doubly_robust.py, LSTDQEvaluator(correction="doubly_robust"))
against independent truth: the backward recursion of the doubly robust return, and the exact values
of a random CMDP over many independent datasets with features too poor for LSTDQ alone."""
from __future__ import annotations

import pytest
import torch
from factories import exact_values, random_cmdp, simulate
from tensordict import TensorDict

from safe_cce.data.dataset import DatasetError
from safe_cce.modules.features import OneHotFeatures, StateFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction import LSTDQEvaluator
from safe_cce.prediction.functional.doubly_robust import (doubly_robust, doubly_robust_returns, observed_trajectories,
                                                          weighted_doubly_robust)

F64 = torch.float64


def test_returns_equal_the_backward_recursion():
    # DR_t = V(s_t) + rho_t (r_t + gamma DR_{t+1} - Q(s_t, a_t)), DR after the last row = V(s_last'), V(s_t) for
    # t >= 1 the fit's next value of row t - 1; rows of a segment opened at a cut do not enter
    g = torch.Generator().manual_seed(0)
    is_init = torch.tensor([1, 0, 0, 0, 1, 0, 0, 0, 1, 0], dtype=torch.bool)
    cut = torch.tensor([0, 0, 1, 0, 0, 0, 0, 0, 0, 0], dtype=torch.bool)
    traj, step = observed_trajectories(is_init, cut)
    assert traj.tolist() == [0, 0, -1, -1, 1, 1, 1, 1, 2, 2] and step.tolist() == [0, 1, 0, 1, 0, 1, 2, 3, 0, 1]
    N, T, C, gamma = 2, 10, 3, 0.8
    q, v, r = (torch.randn(N, T, C, generator=g, dtype=F64), torch.randn(N, T, C, generator=g, dtype=F64),
               torch.randn(T, C, generator=g, dtype=F64))
    v_start = torch.randn(N, 3, C, generator=g, dtype=F64)
    log_ratio = 0.5 * torch.randn(N, T, generator=g, dtype=F64)
    got = doubly_robust_returns(v_start, q, v, r, log_ratio, traj, step, gamma)
    rho = log_ratio.exp()
    for j, rows in enumerate([[0, 1], [4, 5, 6, 7], [8, 9]]):
        dr = v[:, rows[-1]]
        for t in reversed(rows):
            head = v_start[:, j] if t == rows[0] else v[:, t - 1]
            dr = head + rho[:, t, None] * (r[t] + gamma * dr - q[:, t])
        torch.testing.assert_close(got[:, j], dr)
    est, se = doubly_robust(got)
    torch.testing.assert_close(est, got.mean(1))
    torch.testing.assert_close(se, got.std(1) / 3**0.5)


def test_weighted_estimate_and_its_standard_error_equal_the_formula_written_out():
    # WDR = mean_i V_i0 + sum_t gamma^t sum_i w_i rho_it res_it / sum_i w_i rho~_it at trajectory weights w = 1
    # (rho~ holds an ended trajectory's last ratio), written with Python loops; its standard error is the std
    # of the influence J d WDR / d w_i (autograd) over sqrt(J)
    g = torch.Generator().manual_seed(3)
    lengths = [3, 5, 1, 4, 2, 6]
    J, N, C, gamma = len(lengths), 2, 2, 0.9
    traj = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    step = torch.cat([torch.arange(n) for n in lengths])
    T = traj.shape[0]
    v0, q, v = (torch.randn(N, J, C, generator=g, dtype=F64), torch.randn(N, T, C, generator=g, dtype=F64),
                torch.randn(N, T, C, generator=g, dtype=F64))
    r, log_ratio = torch.randn(T, C, generator=g, dtype=F64), 0.5 * torch.randn(N, T, generator=g, dtype=F64)
    est, se = weighted_doubly_robust(v0, q, v, r, log_ratio, traj, step, gamma)

    def written_out(w):
        out = (w[None, :, None] * v0).sum(1) / w.sum()
        rows = [(traj == i).nonzero()[:, 0] for i in range(J)]
        for n in range(N):
            for t in range(max(lengths)):
                num, den = torch.zeros(C, dtype=F64), 0.0
                for i, n_i in enumerate(lengths):
                    rho = log_ratio[n, rows[i]].cumsum(0).exp()[min(t, n_i - 1)]
                    den = den + w[i] * rho
                    if t < n_i:
                        row = rows[i][t]
                        num = num + w[i] * rho * (r[row] + gamma * v[n, row] - q[n, row])
                out[n] = out[n] + gamma**t * num / den
        return out

    w = torch.ones(J, dtype=F64, requires_grad=True)
    ref = written_out(w)
    torch.testing.assert_close(est, ref.detach())
    influence = torch.stack([torch.autograd.grad(ref[n, c], w, retain_graph=True)[0]
                             for n in range(N) for c in range(C)]).reshape(N, C, J) * J
    torch.testing.assert_close(se, influence.std(-1) / J**0.5)
    # every ratio 1: the plain doubly robust estimate and standard error
    ones = torch.zeros(N, T, dtype=F64)
    plain, plain_se = doubly_robust(doubly_robust_returns(v0, q, v, r, ones, traj, step, gamma))
    est1, se1 = weighted_doubly_robust(v0, q, v, r, ones, traj, step, gamma)
    torch.testing.assert_close(est1, plain)
    torch.testing.assert_close(se1, plain_se)


class Constant(StateFeatures):
    """One constant feature: Q(s, a) = w_a, far too poor for the random CMDP's values."""

    dim = 1

    def features(self, obs):
        return torch.ones(obs.shape[0], 1)


def test_unbiased_and_its_std_right_over_independent_datasets_where_lstdq_is_biased():
    # 40 datasets of 300 episodes; a constant feature (LSTDQ alone is off by many std); 3 policies near uniform
    S, A, gamma = 5, 2, 0.9
    m = random_cmdp(S, A)
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    theta = 0.4 * torch.randn(3, pop.param_dim, generator=torch.Generator().manual_seed(1))
    truth = exact_values(m, pop.log_probs(theta, torch.arange(S)).exp().to(F64), gamma)  # [N, 2]
    mu = torch.full((S, A), 1.0 / A, dtype=F64)
    g = torch.Generator().manual_seed(2)
    dr, dr_std, plain, plain_std, wdr, wdr_std = [], [], [], [], [], []
    for _ in range(40):
        data = simulate(m, mu, 300, g)
        for corr, est, std in (("doubly_robust", dr, dr_std), (None, plain, plain_std),
                               ("weighted_doubly_robust", wdr, wdr_std)):
            out = LSTDQEvaluator(data, pop, Constant(), gamma=gamma, correction=corr, replicates=50)(theta)
            est.append(torch.cat([out["value"][:, None], out["constraint"]], 1))
            std.append(torch.cat([out["value_std"][:, None], out["constraint_std"]], 1))
    dr, dr_std, plain, plain_std, wdr, wdr_std = (torch.stack(x) for x in (dr, dr_std, plain, plain_std, wdr, wdr_std))
    spread = dr.std(0)
    # unbiased: the mean over 40 datasets within 3 standard errors of that mean
    assert ((dr.mean(0) - truth).abs() <= 3 * spread / 40**0.5).all(), (dr.mean(0), truth, spread)
    # its std is the spread over datasets (40 datasets: the spread itself is ~11% noisy)
    ratio = dr_std.mean(0) / spread
    assert ((ratio > 0.75) & (ratio < 1.3)).all(), ratio
    covered = ((dr - truth).abs() <= 1.96 * dr_std).to(F64).mean()
    assert covered >= 0.88, covered
    # and the same features without the correction are off by several of their own std (the test can fail)
    assert ((plain.mean(0) - truth).abs() > 3 * plain_std.mean(0)).any()
    # self-normalised: its 1 / J bias (300 episodes) within 3 standard errors of the mean over datasets too,
    # its delta-method std the spread, and coverage as the plain estimate's
    w_spread = wdr.std(0)
    assert ((wdr.mean(0) - truth).abs() <= 3 * w_spread / 40**0.5).all(), (wdr.mean(0), truth, w_spread)
    w_ratio = wdr_std.mean(0) / w_spread
    assert ((w_ratio > 0.75) & (w_ratio < 1.3)).all(), w_ratio
    assert ((wdr - truth).abs() <= 1.96 * wdr_std).to(F64).mean() >= 0.88


def test_bad_inputs_say_what_is_wrong():
    m = random_cmdp()
    data = simulate(m, torch.full((5, 2), 0.5, dtype=F64), 20, torch.Generator().manual_seed(0))
    pop = SoftmaxPopulation(OneHotFeatures(5), 2)
    with pytest.raises(ValueError, match="correction must be one of"):
        LSTDQEvaluator(data, pop, OneHotFeatures(5), gamma=0.9, correction="dr")
    with pytest.raises(ValueError, match="drop initial_observations"):
        LSTDQEvaluator(data, pop, OneHotFeatures(5), gamma=0.9, correction="doubly_robust",
                       initial_observations=torch.arange(5))
    with pytest.raises(DatasetError, match="behaviour_prob"):
        LSTDQEvaluator(data.exclude("behaviour_prob"), pop, OneHotFeatures(5), gamma=0.9, correction="doubly_robust")
    shuffled = data[torch.randperm(data.shape[0], generator=torch.Generator().manual_seed(0))]
    with pytest.raises(DatasetError, match="not in trajectory order"):
        LSTDQEvaluator(shuffled, pop, OneHotFeatures(5), gamma=0.9, correction="doubly_robust")
    with pytest.raises(ValueError, match="at least 2 trajectories"):
        doubly_robust(torch.zeros(1, 1, 2))


def test_a_fit_on_other_data_makes_the_estimate_unbiased_where_its_own_fit_is_not():
    # 12 states x 3 actions, a behaviour taking action 0 with probability 0.91: 40 episodes leave most
    # other pairs untaken, and a one-hot fit on the same episodes values exactly those at the prior (the
    # worst attainable total), so V(s) - Q(s, a_t) is negative on average over the taken actions. Fitted on
    # an independent dataset of the same size (the search part of a split), Q is a fixed function for these
    # episodes: unbiased, its standard error the spread. 60 datasets; exact values of the CMDP.
    S, A, gamma = 12, 3, 0.9
    m = random_cmdp(S, A, seed=1)
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    theta_mu = torch.zeros(1, pop.param_dim)
    theta_mu.view(A, S)[0] = 3.0
    mu = pop.log_probs(theta_mu, torch.arange(S)).exp()[0].to(F64)
    theta = torch.cat([theta_mu, theta_mu + 0.5 * torch.randn(2, pop.param_dim, generator=torch.Generator().manual_seed(5))])
    truth = exact_values(m, pop.log_probs(theta, torch.arange(S)).exp().to(F64), gamma)
    g = torch.Generator().manual_seed(2)
    runs = {"own": ([], []), "other": ([], []), "cross-fitted": ([], [])}
    for _ in range(60):
        other, data = simulate(m, mu, 40, g), simulate(m, mu, 40, g)
        fit = LSTDQEvaluator(other, pop, OneHotFeatures(S), gamma=gamma)
        for name, cv, cross in (("own", None, False), ("other", fit, False), ("cross-fitted", None, True)):
            out = LSTDQEvaluator(data, pop, OneHotFeatures(S), gamma=gamma, correction="doubly_robust",
                                 control_variate=cv, cross_fit=cross)(theta)
            runs[name][0].append(torch.cat([out["value"][:, None], out["constraint"]], 1))
            runs[name][1].append(torch.cat([out["value_std"][:, None], out["constraint_std"]], 1))
    # the other data's fit, and (the default) each half of the data centred on the other half's fit
    for name in ("other", "cross-fitted"):
        est, std = (torch.stack(x) for x in runs[name])
        spread = est.std(0)
        assert ((est.mean(0) - truth).abs() <= 3 * spread / 60**0.5).all(), (name, est.mean(0), truth)
        assert ((std.mean(0) / spread > 0.75) & (std.mean(0) / spread < 1.3)).all(), name
        assert ((est - truth).abs() <= 1.96 * std).to(F64).mean() >= 0.85, name
    own = torch.stack(runs["own"][0])
    # the test has teeth: the own fit is off by many of its spread's standard errors
    assert ((own.mean(0) - truth).abs() > 5 * own.std(0) / 60**0.5).any()


def test_a_control_variate_must_match():
    m = random_cmdp()
    data = simulate(m, torch.full((5, 2), 0.5, dtype=F64), 20, torch.Generator().manual_seed(0))
    pop = SoftmaxPopulation(OneHotFeatures(5), 2)
    fit = LSTDQEvaluator(data, pop, OneHotFeatures(5), gamma=0.9)
    with pytest.raises(ValueError, match="pass correction="):
        LSTDQEvaluator(data, pop, OneHotFeatures(5), gamma=0.9, control_variate=fit)
    with pytest.raises(ValueError, match="share this evaluator's population, value features and gamma"):
        LSTDQEvaluator(data, pop, OneHotFeatures(5), gamma=0.8, correction="doubly_robust", control_variate=fit)
    with pytest.raises(TypeError, match="must be an LSTDQEvaluator"):
        LSTDQEvaluator(data, pop, OneHotFeatures(5), gamma=0.9, correction="doubly_robust", control_variate=object())
    # with its own data as the other data, the estimate is the own fit's
    a = LSTDQEvaluator(data, pop, OneHotFeatures(5), gamma=0.9, correction="doubly_robust",
                       cross_fit=False)(torch.zeros(2, 10))
    b = LSTDQEvaluator(data, pop, OneHotFeatures(5), gamma=0.9, correction="doubly_robust",
                       control_variate=fit)(torch.zeros(2, 10))
    torch.testing.assert_close(a["value"], b["value"])
    torch.testing.assert_close(a["constraint_std"], b["constraint_std"])


def test_an_estimate_at_the_edge_of_the_attainable_range_is_attainable():
    # every reward -1, no cost, no path ends: every policy's V is exactly -1 / (1 - gamma) = -10, G = 0, the
    # attainable range has width 0. The cross-fitted estimate is unbiased and noisy (its fits shrink to 0),
    # so it lies just outside half the time: by its noise, not as an artefact. A far-off estimate still is one.
    m = random_cmdp(5, 2, seed=3)
    m = {**m, "r": torch.full_like(m["r"], -1.0), "c": torch.zeros_like(m["c"]), "p_end": 0.0}
    g = torch.Generator().manual_seed(4)
    data = simulate(m, torch.full((5, 2), 0.5, dtype=F64), 30, g, horizon=80)
    data["next", "reward"] = torch.full_like(data["next", "reward"], -1.0)  # simulate adds noise
    pop = SoftmaxPopulation(OneHotFeatures(5), 2)
    theta = 0.5 * torch.randn(8, pop.param_dim, generator=g)
    ev = LSTDQEvaluator(data, pop, OneHotFeatures(5), gamma=0.9, correction="doubly_robust")
    out = ev(theta)
    assert (out["value"] - (-10.0)).abs().max() < 0.05 and out["constraint"].abs().max() < 1e-12
    assert out["attainable"].all()
    from safe_cce.prediction.functional.bounds import attainable

    far = torch.cat([out["value"][:, None] + 1.0, out["constraint"]], 1)  # 1 above the largest attainable V
    std = torch.cat([out["value_std"][:, None], out["constraint_std"]], 1)
    assert not attainable(far, ev.attainable_range, slack=4.75 * std).any()
