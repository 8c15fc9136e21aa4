"""The pure kernels of off-policy prediction, on plain tensors (no modules, no datasets).

:mod:`~safe_cce.prediction.functional.emphatic` (ETD(lambda) and its closed form) and
:mod:`~safe_cce.prediction.functional.perturbed` (perturbed TD and its closed form) and
:mod:`~safe_cce.prediction.functional.lstdq` (LSTDQ, no importance ratios) and
:mod:`~safe_cce.prediction.functional.doubly_robust` (the per-decision doubly robust correction of a fit), batched over
policies and signals; the private helpers ``_scan`` (the statistics and their solve), ``_sparse``
(sparse features), ``_incremental`` (the step-size loops) and ``_policy_solve`` (the tabular
policy systems) serve them and :class:`~safe_cce.prediction.TabularEvaluator`.
"""
from __future__ import annotations

from safe_cce.utils.lazy import lazy_exports

# {module: [names]}: each imported when one of its names is first used
__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "safe_cce.prediction.functional.emphatic": ["emphatic_td", "emphatic_lstd", "emphatic_statistics",
                                                "emphatic_traces", "solve_statistics", "decaying_step_size"],
    "safe_cce.prediction.functional.perturbed": ["perturbed_td", "perturbed_lstd", "perturbed_statistics"],
    "safe_cce.prediction.functional.lstdq": ["lstdq", "lstdq_system", "lstdq_influence", "default_ridge",
                                             "trajectory_draws", "trajectory_ids"],
    "safe_cce.prediction.functional.doubly_robust": ["doubly_robust_returns", "doubly_robust", "weighted_doubly_robust",
                                                     "observed_trajectories"],
})
