"""The settings of an Off-Pol-CCE run on a finite benchmark and the evaluators it can use.

:class:`FiniteCCEConfig` is what :func:`safe_cce.pipelines.finite_cce.run_finite_cce` runs (and what its
checkpoint and ``summary.json`` record); :data:`EVALUATORS` names every evaluator it accepts.

Examples:
    >>> cfg = FiniteCCEConfig(benchmark="chain_walk", evaluator="etd-lstd")
    >>> cfg.to_dict()["evaluator"], "tabular" in EVALUATORS, has_standard_error(cfg.evaluator)
    ('etd-lstd', True, False)
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from safe_cce.utils.registry import EVALUATORS, TABULAR, has_standard_error

__all__ = ["FiniteCCEConfig", "EVALUATORS", "TABULAR", "has_standard_error"]

# EVALUATORS, TABULAR and has_standard_error come from the one registry (safe_cce.utils.registry)


@dataclass
class FiniteCCEConfig:
    """Settings of one Off-Pol-CCE run on a finite benchmark (all JSON-serialisable).

    Args:
        benchmark: ``"threshold_mdp"``, ``"chain_walk"`` or ``"random_mdp"``; with ``model`` (or
            a ``model=`` CMDPModel passed to :func:`run_finite_cce`), any name for the user's CMDP.
        env_kwargs: benchmark constructor arguments (gamma, alpha, seed, initial_state, ...).
        model: path of a user's CMDP model file (``.pt`` / ``.npz``, see
            :func:`safe_cce_envs.model_file.load_model_file`) to train on instead of a named benchmark.
        seed: seeds data collection and the CEM sampler.
        iterations: CE iterations M.
        samples: n_j, parameter samples per iteration (> 10).
        elite_fraction: rho_j.
        evaluator: ``"tabular"`` (default: certainty equivalence from the data's sufficient
            statistics, :class:`~safe_cce.prediction.TabularEvaluator`), ``"tabular-td0"`` (its
            importance-weighted TD(0) form), ``"etd-lstd"`` (closed-form ETD), ``"etd"``,
            ``"ptd"``, ``"ptd-lstd"``, or ``"exact"``: the model-based
            :class:`~safe_cce.prediction.ExactEvaluator`, which uses no data (an oracle for
            ablations, not an offline method).
        lam, pt, ridge, step_size: evaluator settings (see OffPolicyEvaluator).
        data_steps, data_envs: behaviour data size: ``data_envs`` trajectories of ``data_steps``.
        data_horizon: behaviour trajectory length before a reset (default: ``data_steps``).
        behaviour: ``"uniform"``, ``"lp-mixture"`` (the LP optimum mixed with uniform, 50/50) or
            ``"benchmark"`` (the env's own ``behaviour_table``: scarce_cmdp).
        dataset: path of a saved dataset to use instead of collecting one.
        policy_features: ``"onehot"`` (tabular softmax) or ``"chebyshev"``.
        order: Chebyshev order.
        temperature: softmax temperature tau.
        covariance, init_std, min_std, smoothing, std_smoothing: search distribution.
        weighting, infeasible_rank, strict: elite selection / mean update.
        margin: CEM selects against ``alpha - margin``, a safety margin that absorbs the
            off-policy estimation error; the exact check uses alpha itself.
        confidence: CEM tests feasibility against the upper confidence bound ``G + z std``
            (``"tabular"`` only: its delta-method standard error), a level in ``[0.5, 1)``;
            None tests the estimate itself. The empirical-model LP baseline uses the same bound.
        certify: the level ``1 - delta`` of the held-out certificate (:mod:`safe_cce.certification`):
            ``holdout_fraction`` of the trajectories are kept from the search, the returned policy
            (the search's, a mixture of it with the behaviour, or the behaviour) is the one whose
            bound on that part meets the thresholds, and when none does the run returns the
            fallback and says it is not certified. With ``"tabular"`` the search itself tests the
            certificate's bound on its own part, at the level each candidate is tested at and
            widened by ``1.5 sqrt(T_search / T_holdout)``, to predict the held-out test (level:
            ``confidence`` when set, else ``certify``). None
            (``--no-certify``): no hold-out and no certificate (the paper's pipeline).
        holdout_fraction: the share of trajectories held out for the certificate, in ``(0, 1)``.
        certificate_bound: the held-out bound the certificate rests on (and the search predicts):
            ``"certificate"`` (tight; a large-sample approximation that a rare transition into a far-off
            value, unseen in the held-out part, can break: README "a known limit"), ``"bernstein"`` (an
            empirical Bernstein bound of the same held-out check, which charges a successor the data never
            show: valid at every count, wider) or ``"robust"`` (an L1 ball of models per pair, valid for
            every policy at every count, far wider).
        signal_range: the one-step signals' known range, a ``low, high`` pair per signal (reward, then
            costs: ``[0, 1, 0, 1]``), which the search and the certificate value what the data did not see
            with; None takes the range all the data show, which a cost the data never show (a rare trap)
            falls outside of: every bound, ``"bernstein"`` and ``"robust"`` too, then holds only within it,
            and the claim says so.
        cross_fit: with ``certify``, a second search on the held-out part, certified on the search
            part; the two folds share the level (:func:`~safe_cce.certification.certify_folds`) and
            the better certified candidate is returned, so no candidate is certified on data it was
            chosen on; a fold whose search part estimates the behaviour infeasible tests its search's
            policy alone (``behaviour_is_candidate``). Twice the search time.
        ladder: with ``certify`` and a tabular evaluator, the widths (factors of the certificate's width,
            as the search's 1.5; 0: the search part's estimate itself) at which each fold's search, once
            done, continues ``ladder_iterations`` more, each end a rung (:mod:`~safe_cce.certification.ladder`);
            once every candidate is certified, the held-out test walks the rungs and ``ladder_steps`` points
            between each two in order at the whole level, stopping at the first that fails (a fixed-sequence
            test, ``certify_tables(rungs=...)``), and the best certified is returned. Each width at least 0
            and narrower than the one before.
        ladder_iterations: iterations per rung; None: a fifth of ``iterations``; 0: no ladder.
        ladder_steps: policies on the straight line (in the parameters) between two consecutive rungs, and
            from the search's end to the first, tested in the path's order (0: the rungs alone).
        anchor_count: with ``certify``, a pair the search data visit fewer times keeps the
            behaviour's probability (SPIBB's ``N_wedge``, :class:`~safe_cce.certification.BehaviourAnchoredPopulation`);
            None derives it from the level: the visits below which the certificate's Hoeffding
            radius covers the whole range (the data say nothing of the pair); 0 anchors nothing.
        anchor_rare: what an anchored pair gets: ``"keep"`` (the behaviour's probability,
            Pi_b-SPIBB), ``"drop"`` (0 where its state has a well-visited action; the candidates then
            mix the search with the behaviour so held) or ``"at_most"`` (searched in ``[0, mu]``,
            Pi_<=b-SPIBB). :class:`~safe_cce.certification.BehaviourAnchoredPopulation`.
        device: torch device of the evaluator.
        bootstrap: trajectory-bootstrap replicates of the final policy's estimate (its sampling
            error, reported in the summary beside the margin); 0 skips it.
    """

    benchmark: str = "threshold_mdp"
    env_kwargs: dict = field(default_factory=dict)
    model: str | None = None
    seed: int = 0
    iterations: int = 50
    samples: int = 100
    elite_fraction: float = 0.1
    evaluator: str = "tabular"
    lam: float = 0.1
    pt: float = 0.1
    ridge: float = 1e-6
    step_size: float = 0.01
    data_steps: int = 20_000
    data_envs: int = 1
    data_horizon: int | None = None
    behaviour: str = "uniform"
    dataset: str | None = None
    policy_features: str = "onehot"
    order: int = 4
    temperature: float = 1.0
    covariance: str = "diagonal"
    init_std: float = 1.0
    min_std: float = 0.05
    smoothing: float = 0.7
    std_smoothing: float = 0.5
    weighting: str = "uniform"
    infeasible_rank: str = "objective"
    strict: bool = True
    margin: float = 0.0
    confidence: float | None = None
    certify: float | None = 0.99
    holdout_fraction: float = 0.5
    certificate_bound: str = "certificate"
    signal_range: list[float] | None = None
    cross_fit: bool = False
    ladder: list[float] = field(default_factory=lambda: [1.0, 0.5])
    ladder_iterations: int | None = None
    ladder_steps: int = 7
    anchor_count: int | None = None
    anchor_rare: str = "keep"
    device: str = "cpu"
    bootstrap: int = 20

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
