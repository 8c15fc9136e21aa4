"""The one registry of evaluator names and their own settings (it imports nothing, so the command
line lists the choices before torch is loaded).

Every caller reads it: the estimator classes (:mod:`safe_cce.prediction.estimators`), the
pipelines' config (:mod:`safe_cce.pipelines.config`), the CLI choices and help
(:mod:`safe_cce.cli.common`) and the sweep's method names (:mod:`safe_cce.sweep.methods`).

Examples:
    >>> EVALUATORS
    ('tabular', 'tabular-td0', 'etd', 'etd-lstd', 'ptd', 'ptd-lstd', 'lstdq', 'lstdq-dr', 'exact')
    >>> has_standard_error("tabular"), has_standard_error("lstdq"), sorted(OWN_SETTINGS["etd-lstd"])
    (True, True, ['chunk_size', 'lam', 'ridge'])
"""
from __future__ import annotations

__all__ = ["OFF_POLICY_METHODS", "OWN_SETTINGS", "ANCHOR_RARE", "CERTIFICATE_BOUNDS", "HOLDOUT_BOUNDS", "TABULAR", "Q_EVALUATORS", "EVALUATORS", "has_standard_error", "BENCHMARK_NAMES",
           "FINITE_NAMES", "MODEL_FILE_SUFFIXES"]

# the benchmarks of envs.BENCHMARKS (tests check the two agree), kept here so that the command line
# answers a mistyped name before it imports torch; all but the vehicle have an exact finite model
BENCHMARK_NAMES = ("chain_walk", "random_mdp", "scarce_cmdp", "threshold_mdp", "vehicle")
FINITE_NAMES = ("chain_walk", "random_mdp", "scarce_cmdp", "threshold_mdp")
# a user's finite CMDP on disk (envs.model_file), accepted wherever a finite benchmark name is
MODEL_FILE_SUFFIXES = (".pt", ".npz")

# the paper's linear off-policy TD methods (OffPolicyEvaluator), each with the settings it owns
OWN_SETTINGS: dict[str, frozenset[str]] = {
    "etd": frozenset({"lam", "step_size"}), "etd-lstd": frozenset({"lam", "ridge", "chunk_size"}),
    "ptd": frozenset({"pt", "step_size"}), "ptd-lstd": frozenset({"pt", "ridge"}),
}
OFF_POLICY_METHODS = tuple(OWN_SETTINGS)
# the tabular sufficient-statistics estimators (TabularEvaluator), by pipeline name
TABULAR = {"tabular": "certainty-equivalence", "tabular-td0": "td0"}
# the action-value estimators (LSTDQEvaluator, its ridge chosen from the data), by pipeline name: its
# ``correction`` (None: LSTDQ alone, no importance ratios; "doubly_robust": LSTDQ's fit as the control
# variate of the per-decision importance-weighted estimate, unbiased whatever the features)
Q_EVALUATORS = {"lstdq": None, "lstdq-dr": "doubly_robust"}
# what SPIBB's anchored family does with a rare pair (BehaviourAnchoredPopulation's ``rare``)
ANCHOR_RARE = ("keep", "drop", "at_most")
# the held-out bounds a finite certificate can rest on (FiniteCCEConfig.certificate_bound): the fixed-policy
# certificate (a large-sample quadrature with a variance floor, tight), the same check with an empirical
# Bernstein bound (valid at every count, also for a rare transition the held-out part never shows; wider), or
# the robust one (an L1 ball of models per pair, valid for every policy at once; far wider)
CERTIFICATE_BOUNDS = ("certificate", "bernstein", "robust")
# how run_offline_cce bounds a held-out candidate (OfflineCCEConfig.holdout_bound)
HOLDOUT_BOUNDS = ("auto", "certificate", "bernstein", "robust", "guarded", "doubly_robust", "normal")
# every evaluator a finite pipeline takes, the model-based oracle last (an ablation, not an offline method)
EVALUATORS = (*TABULAR, *OFF_POLICY_METHODS, *Q_EVALUATORS, "exact")


def has_standard_error(evaluator: str) -> bool:
    """Whether ``evaluator`` returns the standard error a confidence bound needs (certainty equivalence, LSTDQ)."""
    return TABULAR.get(evaluator) == "certainty-equivalence" or evaluator in Q_EVALUATORS
