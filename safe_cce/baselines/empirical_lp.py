"""The empirical-model LP: the simplest offline competitor of Off-Pol-CCE on tabular data.

Solve Altman's CMDP linear program on the certainty-equivalent model of the data (the same
model :class:`~safe_cce.prediction.TabularEvaluator` evaluates), with the same pessimistic rule
for pairs the data never visit, and optionally with the same confidence bound on the
constraints: the LP is re-solved against ``alpha - z * std(pi)`` with the delta-method standard
error of its own policy until the tightening settles (a fixed-point iteration; the bound is not
linear in the occupation measure, so no single LP holds it).
"""
from __future__ import annotations

import math
from statistics import NormalDist

import torch

from safe_cce.cmdp.model import CMDPModel
from safe_cce.prediction.statistics import TabularStatistics
from safe_cce.prediction.tabular import TabularEvaluator
from safe_cce.cmdp.solvers import solve_cmdp_lp

__all__ = ["empirical_model", "solve_empirical_lp"]


def empirical_model(statistics: TabularStatistics, *, gamma: float, initial: torch.Tensor,
                    maximize: bool = True) -> CMDPModel:
    """The certainty-equivalent CMDP of the data, with two absorbing states appended.

    State ``S`` is the terminal state (value 0); state ``S + 1`` is the pessimistic one that
    every unvisited pair leads to, paying the worst observed one-step signal forever (the
    smallest reward, or the largest cost-to-go, and the largest costs).

    Args:
        statistics: the data's sufficient statistics.
        gamma: discount factor.
        initial: ``[S]`` start distribution.
        maximize: objective direction (which reward is the worst).

    Returns:
        a float64 :class:`~safe_cce.cmdp.model.CMDPModel` over ``S + 2`` states.
    """
    st = statistics
    S, A, C = st.num_states, st.num_actions, st.num_signals
    worst = st.worst_signal(maximize)
    n = st.pair_count().reshape(-1)
    P = torch.zeros(S * A, S + 2, dtype=torch.float64).index_put_((st.pair, st.successor), st.count, accumulate=True)
    signal = st.pair_sum(st.signal_sum) / n.clamp_min(1)[:, None]
    P[n == 0, S + 1] = 1.0
    signal[n == 0] = worst
    P = P / P.sum(-1, keepdim=True)
    sink = torch.zeros(2, A, S + 2, dtype=torch.float64)
    sink[0, :, S], sink[1, :, S + 1] = 1.0, 1.0
    transition = torch.cat([P.reshape(S, A, S + 2), sink])
    signals = torch.cat([signal.reshape(S, A, C), torch.zeros(1, A, C, dtype=torch.float64),
                         worst.expand(1, A, C)])
    beta = torch.cat([torch.as_tensor(initial, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)])
    return CMDPModel(transition, signals[..., 0], signals[..., 1:], beta, gamma, maximize)


def solve_empirical_lp(
    statistics: TabularStatistics,
    thresholds: torch.Tensor,
    *,
    gamma: float,
    initial: torch.Tensor,
    maximize: bool = True,
    confidence: float | None = None,
    rounds: int = 8,
) -> dict:
    """The CMDP LP on the empirical model, optionally with a confidence bound on the constraints.

    Args:
        statistics: the data's sufficient statistics.
        thresholds: ``[K]`` alpha.
        gamma: discount.
        initial: ``[S]`` start distribution.
        maximize: objective direction.
        confidence: one-sided level of the bound ``G + z std <= alpha`` (None: the plain LP).
        rounds: at most this many re-solves of the tightening iteration.

    Returns:
        dict with ``status``, ``policy`` ``[S, A]`` (None when infeasible), the empirical
        ``estimate`` (value, constraint, constraint_std) and ``thresholds_used``.

    Examples:
        >>> import safe_cce_envs as envs
        >>> from safe_cce.data.dataset import UniformBehaviour, collect
        >>> env = envs.ThresholdMDP(batch_size=[50], horizon=20)
        >>> st = TabularStatistics.from_dataset(collect(env, UniformBehaviour(4), 20, seed=0), 400, 4)
        >>> res = solve_empirical_lp(st, env.thresholds, gamma=0.9, initial=env.model.initial)
        >>> res["status"], res["policy"].shape
        ('optimal', torch.Size([400, 4]))
    """
    model = empirical_model(statistics, gamma=gamma, initial=initial, maximize=maximize)
    S = statistics.num_states
    alpha = torch.as_tensor(thresholds, dtype=torch.float64).reshape(-1)
    z = 0.0 if confidence is None else NormalDist().inv_cdf(float(confidence))
    judge = TabularEvaluator(statistics, None, gamma=gamma,
                             initial=initial, maximize=maximize)
    used, result = alpha.clone(), None
    for _ in range(max(1, int(rounds)) if z > 0 else 1):
        lp = solve_cmdp_lp(model, used)
        if not lp.feasible:
            break
        policy = lp.policy[:S].double()
        est = judge.evaluate_tables(policy[None])
        result = {"status": "optimal", "policy": policy, "thresholds_used": used.tolist(), "estimate": {
            "value": float(est["value"][0]), "constraint": est["constraint"][0].tolist(),
            "constraint_std": est["constraint_std"][0].tolist(), "value_std": float(est["value_std"][0])}}
        tighter = alpha - z * est["constraint_std"][0]
        if torch.allclose(tighter, used, atol=1e-6):
            break
        used = tighter
    if result is None:
        return {"status": "infeasible", "policy": None, "thresholds_used": used.tolist(),
                "estimate": {"value": math.nan, "constraint": [math.nan] * alpha.numel()}}
    return result
