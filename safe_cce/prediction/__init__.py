"""PREDICT: off-policy evaluation of many target policies from one behaviour trajectory.

The functional core works on plain tensors: features ``phi [T, m]`` and ``next_phi [T, m]`` of
the behaviour trajectory, per-step ``signals [T, C]`` (reward, then costs), importance ratios
``eta [N, T]`` of ``N`` target policies, and returns linear weights ``[N, m, C]`` for all
policies and signals at once.

* :func:`emphatic_td` / :func:`emphatic_lstd`: ETD(lambda) with interest 1 (the paper) and its
  closed-form fixed point (batched, no loop over ``t``).
* :func:`perturbed_td` / :func:`perturbed_lstd`: perturbed TD and its fixed point.
* :class:`OffPolicyEvaluator`: the TensorDict module over a dataset, a policy population and
  value features that runs one of them for a whole population (``theta [N, d]``);
  :class:`EmphaticTD`, :class:`EmphaticLSTD`, :class:`PerturbedTD`, :class:`PerturbedLSTD`: the
  same as one object per method, each taking only its own settings (:func:`make_estimator`).
* :class:`TabularEvaluator`: the same contract from the data's sufficient statistics
  (:class:`TabularStatistics`): certainty equivalence with a delta-method standard error, or
  importance-weighted TD(0); its cost does not grow with the number of transitions.
* :class:`ExactEvaluator`: the same contract, evaluated exactly on a known finite CMDP (an
  oracle for ablations: it separates CEM's search error from the estimation error).
* :class:`LSTDQEvaluator`: the same contract for function approximation without importance
  ratios: the LSTDQ fixed point of each target policy's linear action value
  (:func:`~safe_cce.prediction.functional.lstdq.lstdq`), one batched solve for the population,
  with a trajectory-bootstrap standard error (and a ``"delta"`` bound).
* :class:`ReliableEvaluator`: a trust region around the behaviour for any of them (estimates
  with a low importance-weight ESS or outside the attainable range are replaced by bounds).
"""
from __future__ import annotations

from safe_cce.prediction.functional._scan import solve_statistics
from safe_cce.prediction.functional.emphatic import (
    decaying_step_size,
    emphatic_lstd,
    emphatic_statistics,
    emphatic_td,
    emphatic_traces,
)
from safe_cce.prediction.functional.perturbed import perturbed_lstd, perturbed_statistics, perturbed_td
from safe_cce.prediction.evaluators import METHODS, OffPolicyEvaluator  # noqa: E402  (uses the core above)
from safe_cce.prediction.oracle import ExactEvaluator  # noqa: E402
from safe_cce.prediction.reliable import ReliableEvaluator  # noqa: E402
from safe_cce.prediction.statistics import TabularStatistics  # noqa: E402
from safe_cce.prediction.tabular import TabularEvaluator  # noqa: E402
from safe_cce.prediction.q_evaluation import LSTDQEvaluator  # noqa: E402
from safe_cce.prediction.estimators import (  # noqa: E402
    ESTIMATORS, EmphaticLSTD, EmphaticTD, PerturbedLSTD, PerturbedTD, make_estimator,
)

__all__ = [
    "OffPolicyEvaluator",
    "EmphaticTD",
    "EmphaticLSTD",
    "PerturbedTD",
    "PerturbedLSTD",
    "ESTIMATORS",
    "make_estimator",
    "ExactEvaluator",
    "ReliableEvaluator",
    "TabularEvaluator",
    "LSTDQEvaluator",
    "TabularStatistics",
    "METHODS",
    "emphatic_td",
    "emphatic_lstd",
    "emphatic_statistics",
    "emphatic_traces",
    "perturbed_td",
    "perturbed_lstd",
    "perturbed_statistics",
    "solve_statistics",
    "decaying_step_size",
]
