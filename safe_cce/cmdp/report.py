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
    """The LP optimum and, where V/V* does not order policies (a minimised objective, or a maximised one whose
    optimum is not positive), the worst unconstrained value that scales the share instead."""
    lp = solve_cmdp_lp(model64, torch.as_tensor(thresholds).double())
    worst = None
    if not model64.maximize or not (lp.feasible and lp.value > 0):
        worst = float(value_iteration(model64, maximize=not model64.maximize).value)
    return {"lp": lp, "worst_value": worst}


def policy_report(model64, table: torch.Tensor, thresholds, reference: dict, prefix: str = "final_") -> dict:
    """Exact V and G of a policy table, its feasibility and its distance to the LP optimum.

    ``fraction_of_lp_optimum`` is ``V / V*`` for a maximised objective with ``V* > 0`` and
    ``(V_worst - V) / (V_worst - V*)`` otherwise (``V_worst`` the unconstrained worst value: the
    maximum of a cost-to-go, the minimum of a value), so 1 is optimal either way and a worse
    policy always scores less. ``V / V*`` with ``V* <= 0`` would not: on CliffWalking-v1 (every
    reward negative, V* = -10.41) a policy worth -23.44 read as 2.25.

    ``prefix`` names the policy's keys (``final_exact_value``, ...); the share and the gap are
    ``fraction_of_lp_optimum`` and ``optimality_gap`` for the returned policy (``prefix`` ``"final_"`` or
    ``""``) and carry the prefix otherwise (``search_fraction_of_lp_optimum``), so a report of another
    policy beside the returned one never overwrites the returned policy's share.
    """
    exact = evaluate_policy(model64, table)
    lp, worst = reference["lp"], reference["worst_value"]
    value = float(exact["value"])
    constraint = [float(c) for c in exact["constraint"]]
    alpha = torch.as_tensor(thresholds).tolist()
    share = "" if prefix in ("final_", "") else prefix
    if not lp.feasible:
        fraction = math.nan
    elif model64.maximize and worst is None:
        fraction = value / lp.value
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
        f"{share}optimality_gap": value - lp.value if lp.feasible else math.nan,
        f"{share}fraction_of_lp_optimum": fraction,
    }
