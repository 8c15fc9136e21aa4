"""The problem: a finite constrained MDP and what can be computed about it exactly.

:class:`CMDPModel` holds transition ``[S, A, S]``, reward ``[S, A]``, cost ``[S, A, K]``, initial
``[S]``, gamma and the objective's direction; :mod:`~safe_cce.cmdp.exact` evaluates policy
tables exactly, :mod:`~safe_cce.cmdp.solvers` solves it (value iteration and Altman's CMDP LP),
:mod:`~safe_cce.cmdp.report` reports a policy's exact V, G, feasibility and LP gap, and
:mod:`~safe_cce.cmdp.toy_text` reads a gymnasium toy-text env's own table as a CMDP.
"""
from __future__ import annotations

from safe_cce.utils.lazy import lazy_exports

# {module: [names]}: each imported when one of its names is first used
__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "safe_cce.cmdp.model": ["CMDPModel"],
    "safe_cce.cmdp.exact": ["evaluate_policy", "occupation_measure", "validate_policy", "resolve_initial"],
    "safe_cce.cmdp.solvers": ["ValueIterationResult", "value_iteration", "LPResult", "solve_cmdp_lp",
                              "policy_from_occupation"],
    "safe_cce.cmdp.report": ["optimum_reference", "policy_report"],
    "safe_cce.cmdp.toy_text": ["toy_text_model"],
})
