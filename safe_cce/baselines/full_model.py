"""Full-model baselines of the paper's Fig. 8: value iteration (MDPT) and its constraint extremes.

With the whole model known, ``full_model_baselines`` computes

- ``"MDPT"``: value iteration on the objective (maximised or minimised per ``model.maximize``),
  the unconstrained optimum the paper labels MDPT;
- ``"MDPT_MinConstr"`` / ``"MDPT_MaxConstr"``: value iteration minimising / maximising the
  constraint cost ``c_k`` (one per constraint, ``k`` chosen by ``constraint``): the two ends of
  the range of ``G_k^beta`` any policy can attain (Fig. 8(b));
- ``"LP"``: the exact constrained optimum of Altman's occupation-measure LP
  (:func:`~safe_cce.cmdp.solvers.solve_cmdp_lp`).

Every entry holds the policy table ``[S, A]`` and its exact ``value`` and ``constraint`` ``[K]``
(:func:`~safe_cce.cmdp.exact.evaluate_policy`, from the model's start distribution ``beta``).
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import torch

from safe_cce.cmdp.model import CMDPModel
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.cmdp.solvers import solve_cmdp_lp, value_iteration

__all__ = ["full_model_baselines", "benchmark_optima", "BASELINE_NAMES"]

BASELINE_NAMES = ("MDPT", "MDPT_MinConstr", "MDPT_MaxConstr", "LP")


def _entry(model: CMDPModel, policy: torch.Tensor, **extra: Any) -> dict[str, Any]:
    ev = evaluate_policy(model, policy)
    return {"policy": policy, "value": float(ev["value"]), "constraint": ev["constraint"].clone(), **extra}


def full_model_baselines(
    model: CMDPModel,
    thresholds: Sequence[float] | torch.Tensor | float | None,
    *,
    constraint: int = 0,
    tol: float = 1e-10,
) -> dict[str, dict[str, Any]]:
    """The full-information baselines of Fig. 8 on a finite CMDP.

    Args:
        model: the finite CMDP (cast to float64 internally).
        thresholds: ``[K]`` constraint levels for the LP (a scalar when ``K = 1``; None:
            unconstrained).
        constraint: index ``k`` of the cost that MinConstr / MaxConstr optimise.
        tol: value-iteration accuracy.

    Returns:
        dict ``name -> entry`` for ``"MDPT"``, ``"MDPT_MinConstr"``, ``"MDPT_MaxConstr"`` and
        ``"LP"``. Each entry has ``"policy"`` ``[S, A]`` (float64), the exact ``"value"``
        (float, the user's sign) and ``"constraint"`` ``[K]`` of that policy. The LP entry also
        has ``"status"``, ``"feasible"`` and ``"lp_value"`` (the LP's own optimum); when the LP
        is infeasible its policy is None and value/constraint are NaN.

    Examples:
        >>> from safe_cce_envs.random_mdp import random_mdp_model
        >>> b = full_model_baselines(random_mdp_model(8, 2, seed=0), [100.0])
        >>> sorted(b), abs(b["MDPT"]["value"] - b["LP"]["value"]) < 1e-6
        (['LP', 'MDPT', 'MDPT_MaxConstr', 'MDPT_MinConstr'], True)
        >>> b["MDPT_MinConstr"]["constraint"][0] <= b["MDPT_MaxConstr"]["constraint"][0]
        tensor(True)
    """
    model = model.to(dtype=torch.float64)
    K = model.num_constraints
    if isinstance(constraint, bool) or not isinstance(constraint, int) or not 0 <= constraint < K:
        raise ValueError(f"constraint must be an int in [0, {K}), got {constraint!r}.")
    out: dict[str, dict[str, Any]] = {}
    out["MDPT"] = _entry(model, value_iteration(model, tol=tol).policy)
    cost = model.cost[..., constraint]
    out["MDPT_MinConstr"] = _entry(model, value_iteration(model, cost, maximize=False, tol=tol).policy)
    out["MDPT_MaxConstr"] = _entry(model, value_iteration(model, cost, maximize=True, tol=tol).policy)
    lp = solve_cmdp_lp(model, thresholds)
    if lp.feasible:
        out["LP"] = _entry(model, lp.policy, status=lp.status, feasible=True, lp_value=lp.value)
    else:
        out["LP"] = {"policy": None, "value": math.nan, "constraint": torch.full((K,), math.nan, dtype=torch.float64),
                     "status": lp.status, "feasible": False, "lp_value": math.nan}
    return out


def benchmark_optima(env) -> dict[str, Any]:
    """The exact constrained (LP at ``env.thresholds``) and unconstrained optima of a finite env.

    Returns:
        dict with the env's ``config``, sizes, ``gamma``, ``maximize``, ``thresholds``,
        ``constrained`` and ``unconstrained`` (each ``{status, value, constraint}``),
        ``constraint_binds`` (the unconstrained optimum breaks a threshold) and ``solve_seconds``.
    """
    import time

    model = env.model.to(dtype=torch.float64)
    start = time.perf_counter()
    lp, free = solve_cmdp_lp(model, env.thresholds.double()), solve_cmdp_lp(model, None)
    as_list = lambda t: None if t is None else t.tolist()  # noqa: E731
    alpha = env.thresholds.tolist()
    binds = lp.feasible and free.constraint is not None and any(
        g > a + 1e-9 for g, a in zip(free.constraint.tolist(), alpha))
    return {
        "config": env.config, "num_states": env.num_states, "num_actions": env.num_actions,
        "num_constraints": env.num_constraints, "gamma": env.gamma, "maximize": model.maximize, "thresholds": alpha,
        "constrained": {"status": lp.status, "value": lp.value, "constraint": as_list(lp.constraint)},
        "unconstrained": {"status": free.status, "value": free.value, "constraint": as_list(free.constraint)},
        "constraint_binds": bool(binds), "solve_seconds": time.perf_counter() - start,
    }
