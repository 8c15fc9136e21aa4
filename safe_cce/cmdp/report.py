"""Exact judgement of a learned policy table: its V and G, feasibility and share of the LP optimum.

One report for every finite pipeline (CCE, CAC, the empirical LP, sweeps, ``safe-cce evaluate``).
"""
from __future__ import annotations

import math

import torch

from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.cmdp.solvers import solve_cmdp_lp, value_iteration

__all__ = ["optimum_reference", "policy_report"]


def optimum_reference(model64, thresholds) -> dict:
    """The LP optimum and, for a minimised objective, the worst unconstrained value (the scale of V/V*)."""
    lp = solve_cmdp_lp(model64, torch.as_tensor(thresholds).double())
    worst = None if model64.maximize else float(value_iteration(model64, maximize=True).value)
    return {"lp": lp, "worst_value": worst}


def policy_report(model64, table: torch.Tensor, thresholds, reference: dict, prefix: str = "final_") -> dict:
    """Exact V and G of a policy table, its feasibility and its distance to the LP optimum.

    ``fraction_of_lp_optimum`` is ``V / V*`` for a maximised objective and
    ``(V_worst - V) / (V_worst - V*)`` for a minimised one (``V_worst`` the unconstrained
    maximum of the cost-to-go), so 1 is optimal either way.
    """
    exact = evaluate_policy(model64, table)
    lp, worst = reference["lp"], reference["worst_value"]
    value = float(exact["value"])
    constraint = [float(c) for c in exact["constraint"]]
    alpha = torch.as_tensor(thresholds).tolist()
    if not lp.feasible:
        fraction = math.nan
    elif model64.maximize:
        fraction = value / lp.value if lp.value else math.nan
    else:
        fraction = (worst - value) / (worst - lp.value) if worst != lp.value else math.nan
    return {
        "thresholds": alpha,
        "maximize": model64.maximize,
        f"{prefix}exact_value": value,
        f"{prefix}exact_constraint": constraint,
        f"{prefix}feasible": all(c <= a + 1e-9 for c, a in zip(constraint, alpha)),
        "lp_value": lp.value,
        "lp_status": lp.status,
        "lp_constraint": None if lp.constraint is None else lp.constraint.tolist(),
        "worst_value": worst,
        "optimality_gap": value - lp.value if lp.feasible else math.nan,
        "fraction_of_lp_optimum": fraction,
    }
