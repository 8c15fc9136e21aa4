"""Runs on the finite benchmarks end to end, into a run folder (checkpoint, metrics.csv, summary.json, final_policy.pt).

:mod:`~safe_cce.pipelines.finite_cce` (``run_finite_cce``, a named benchmark or your
``CMDPModel``), :mod:`~safe_cce.pipelines.finite_cac` (its CAC sibling) and
:mod:`~safe_cce.pipelines.empirical_lp` (the empirical-model LP as a run) join the core with the
benchmarks of ``envs/``; :mod:`~safe_cce.pipelines.offline_cce` (``run_offline_cce``) runs CCE on
any TorchRL env with a cost, from your data, policy family and evaluator; :mod:`~safe_cce.pipelines.config` holds ``FiniteCCEConfig`` and
``EVALUATORS``, :mod:`~safe_cce.pipelines.summary` the metrics rows and summary,
:mod:`~safe_cce.pipelines.presets` the per-benchmark defaults, :mod:`~safe_cce.pipelines.checks`
the checks of user settings, :mod:`~safe_cce.pipelines.policy_evaluation` a policy file evaluated.
"""
from __future__ import annotations

from safe_cce.utils.lazy import lazy_exports

# {module: [names]}: each imported when one of its names is first used
__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "safe_cce.pipelines.config": ["FiniteCCEConfig", "EVALUATORS", "TABULAR", "has_standard_error"],
    "safe_cce.pipelines.finite_cce": ["build_finite_cce", "run_finite_cce", "make_finite_env"],
    "safe_cce.pipelines.finite_cac": ["FiniteCACConfig", "run_finite_cac"],
    "safe_cce.pipelines.empirical_lp": ["run_empirical_lp"],
    "safe_cce.pipelines.summary": ["describe_final_estimate"],
    "safe_cce.pipelines.presets": ["CCE_PRESETS", "cce_preset"],
    "safe_cce.pipelines.policy_evaluation": ["evaluate_policy_file"],
    "safe_cce.pipelines.offline_cce": ["OfflineCCEConfig", "run_offline_cce", "episode_returns"],
})
