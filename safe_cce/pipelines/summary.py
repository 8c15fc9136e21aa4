"""What a finite Off-Pol-CCE run reports: its ``metrics.csv`` rows and the parts of ``summary.json``.

Used by :func:`safe_cce.pipelines.finite_cce.run_finite_cce`: the per-iteration row of estimated and exact
V and G, the final policy's estimate with its sampling error, the empirical-model LP on the same
data, the count of infeasible iterations after the first feasible one, and a one-line description
of the final estimate for the command line and the recipes.
"""
from __future__ import annotations

from statistics import NormalDist

import torch

from safe_cce.trainers.contract import estimate_row
from safe_cce.cmdp.report import policy_report
from safe_cce.pipelines.config import FiniteCCEConfig
from safe_cce.baselines.empirical_lp import solve_empirical_lp
from safe_cce.prediction.statistics import TabularStatistics
from safe_cce.prediction.evaluators import OffPolicyEvaluator
from safe_cce.prediction.tabular import TabularEvaluator
from safe_cce.prediction.q_evaluation import LSTDQEvaluator

__all__ = ["describe_lp", "describe_false_claim", "claim_lines", "metrics_row", "final_estimate", "empirical_lp_summary",
           "infeasible_after_first", "describe_final_estimate"]


def metrics_row(metrics, exact, K: int) -> dict[str, float]:
    """One ``metrics.csv`` row: the trainer's metrics of an iteration beside the exact V and G.

    Args:
        metrics: the trainer's metrics of the iteration (``iteration`` 0-based, ``value_estimate``,
            ``constraint_estimate [K]``, optionally ``constraint_bound [K]`` and diagnostics).
        exact: the exact evaluation of the mean policy (``value``, ``constraint [K]``).
        K: number of constraints.

    Returns:
        The row: 1-based ``iteration``, ``estimated_*``, ``constraint_bound_*``, ``exact_*`` and
        the diagnostics present in ``metrics``, as floats.
    """
    row = estimate_row(metrics)
    if "constraint_bound" in metrics.keys():
        for k in range(K):
            row[f"constraint_bound_{k}"] = float(metrics["constraint_bound"][k])
    row["exact_value"] = float(exact["value"])
    for k in range(K):
        row[f"exact_constraint_{k}"] = float(exact["constraint"][k])
    for key in ("num_feasible", "elite_value_mean", "value_q10", "value_q50", "value_q90", "std_mean",
                "ess_mean", "max_ratio_mean", "mean_coverage"):
        if key in metrics.keys():
            row[key] = float(metrics[key])
    return row


def empirical_lp_summary(parts: dict, env, config: FiniteCCEConfig, model64, reference: dict) -> dict:
    """The empirical-model LP on the same data (with the run's confidence bound), judged exactly."""
    evaluator = parts["evaluator"]
    if parts.get("statistics") is not None:  # all the data, the held-out part included: the LP is a baseline
        stats = parts["statistics"]
    elif isinstance(evaluator, TabularEvaluator):
        stats = evaluator.statistics
    else:
        stats = TabularStatistics.from_dataset(parts["dataset"], env.num_states, env.num_actions)
    res = solve_empirical_lp(stats, env.thresholds.double(), gamma=env.gamma, initial=env.model.initial.double(),
                             maximize=env.model.maximize, confidence=config.confidence)
    out = {"status": res["status"], "confidence": config.confidence, "thresholds_used": res["thresholds_used"],
           "estimate": res["estimate"]}
    if res["policy"] is not None:
        report = policy_report(model64, res["policy"], env.thresholds, reference)
        out.update({k: report[k] for k in ("final_exact_value", "final_exact_constraint", "final_feasible",
                                           "fraction_of_lp_optimum")})
    return out


def _z_bound(est: dict, confidence: float) -> list[float]:
    """The constraints' one-sided normal upper bounds ``G + z sd`` at ``confidence``."""
    z = NormalDist().inv_cdf(confidence)
    return [g + z * sd for g, sd in zip(est["constraint"], est["constraint_sd"])]


def final_estimate(evaluator, theta: torch.Tensor, config: FiniteCCEConfig) -> dict:
    """The final policy's estimate and its sampling error: the delta-method std of the tabular
    evaluator (with the confidence bound used), the linearised trajectory bootstrap of LSTDQ, or a
    trajectory bootstrap of an off-policy one."""
    out = evaluator(theta[None])
    est = {"value": float(out["value"][0]), "constraint": [float(c) for c in out["constraint"][0]]}
    if isinstance(evaluator, TabularEvaluator) and evaluator.estimator == "certainty-equivalence":
        est.update(sd_method="delta", value_sd=float(out["value_std"][0]),
                   constraint_sd=[float(c) for c in out["constraint_std"][0]], margin=config.margin,
                   confidence=config.confidence, coverage=float(out["coverage"][0]))
        if evaluator.bound is not None:  # the search's own bound (certified runs: the predicted held-out test)
            est.update(bound=evaluator.bound, bound_scale=evaluator.bound_scale, confidence=evaluator.confidence,
                       constraint_bound=[float(c) for c in out["constraint_bound"][0]], data="search part")
        elif config.confidence is not None:
            est["constraint_bound"] = _z_bound(est, config.confidence)
        return est
    if isinstance(evaluator, LSTDQEvaluator):  # its own (linearised) trajectory-bootstrap std
        est.update(sd_method="bootstrap", bootstrap_replicates=evaluator.replicates, margin=config.margin,
                   value_sd=float(out["value_std"][0]), constraint_sd=[float(c) for c in out["constraint_std"][0]])
        if config.confidence is not None:
            est["constraint_bound"] = _z_bound(est, config.confidence)
        return est
    if config.bootstrap and isinstance(evaluator, OffPolicyEvaluator):
        if evaluator.num_trajectories < 2:
            est["bootstrap_skipped"] = "the dataset is a single trajectory (the bootstrap redraws trajectories)"
            return est
        boot = evaluator.bootstrap(theta[None], replicates=config.bootstrap, seed=config.seed)
        est.update(bootstrap_replicates=config.bootstrap, value_sd=float(boot["value"][:, 0].std()),
                   constraint_sd=[float(c) for c in boot["constraint"][:, 0].std(0)], margin=config.margin,
                   sd_method="bootstrap")
    return est


def describe_lp(summary: dict, fmt) -> str:
    """The LP optimum and the run's gap to it, or that the LP is infeasible (then no policy meets alpha).

    Examples:
        >>> describe_lp({"lp_status": "infeasible", "lp_value": float("nan")}, str)
        'the LP is infeasible: no policy meets alpha, so nothing can be feasible'
    """
    if summary.get("lp_status", "optimal") != "optimal":
        return f"the LP is {summary['lp_status']}: no policy meets alpha, so nothing can be feasible"
    return f"LP optimum V* = {fmt(summary['lp_value'])}, gap {fmt(summary['optimality_gap'])}"


def describe_false_claim(summary: dict) -> str | None:
    """A warning line when the run claims certified feasibility and the exact check (a finite model's truth) says
    the returned policy breaks a threshold; None otherwise.

    The certificate holds at its level, and its quadrature is a large-sample approximation (README "a known
    limit"): where the truth is known, a claim it contradicts is said out loud, not left beside it.

    Examples:
        >>> describe_false_claim({"certificate": {"certified": True, "confidence": 0.99}, "final_feasible": False,
        ...                       "final_exact_constraint": [0.83], "thresholds": [0.7]})[:51]
        'the claim above is FALSE in truth: exact G = [0.83]'
    """
    cert = summary.get("certificate") or {}
    if not cert.get("certified") or summary.get("final_feasible", True):
        return None
    causes = []
    if not ((cert.get("data") or {}).get("signal_range") or {}).get("given", True):
        causes.append("a cost beyond the data's signal range, which the data never show, is not covered: declare "
                      "the known range with --signal-range")
    if cert.get("bound", "certificate") == "certificate":
        causes.append("a rare transition the held-out part never showed breaks the certificate's approximation: see "
                      "README 'a known limit', and --certificate-bound bernstein")
    return (f"the claim above is FALSE in truth: exact G = {[round(g, 4) for g in summary['final_exact_constraint']]} "
            f"> alpha {[float(f'{a:.6g}') for a in summary['thresholds']]} (a claim at "
            f"{cert.get('confidence', float('nan')):g} may fail" + "".join(f"; {c}" for c in causes) + ")")


def claim_lines(summary: dict) -> list[str]:
    """What the run claims (:func:`~safe_cce.certification.describe_certificate`), what a claim rests on
    (:func:`~safe_cce.certification.certificate.describe_grounds`, its own line) and, where the exact check
    contradicts a certified claim, :func:`describe_false_claim`: the lines train and the recipes print."""
    from safe_cce.certification.certificate import describe_certificate, describe_grounds

    cert = summary.get("certificate")
    grounds, false_claim = describe_grounds(cert), describe_false_claim(summary)
    return [describe_certificate(cert, with_grounds=False)] + ([f"  the claim holds {grounds}"] if grounds else []) + (
        [false_claim] if false_claim else [])


def describe_final_estimate(summary: dict) -> str | None:
    """One line on the final policy's estimate and its bootstrap std (None without a bootstrap).

    Examples:
        >>> describe_final_estimate({"final_estimate": {"value": 1.0, "constraint": [0.5], "value_sd": 0.1,
        ...     "constraint_sd": [0.2], "bootstrap_replicates": 20, "margin": 0.3}})
        'its off-policy estimate: V = 1 +- 0.1, G = [0.5] +- [0.2] (bootstrap std, 20 replicates; margin 0.3)'
    """
    est = summary.get("final_estimate") or {}
    if "constraint_sd" not in est:
        return None
    r = lambda xs: [float(f"{x:.4g}") for x in xs]  # noqa: E731
    head = (f"its off-policy estimate: V = {est['value']:.4g} +- {est['value_sd']:.4g}, G = {r(est['constraint'])} "
            f"+- {r(est['constraint_sd'])} ")
    if est.get("sd_method") == "delta" and est.get("bound"):
        return head + (f"(delta-method std, on the search part; its {est['bound']} bound x {est['bound_scale']:.3g}, "
                       f"the predicted held-out test: G <= {r(est['constraint_bound'])} at {est['confidence']:g})")
    if est.get("sd_method") == "delta":
        bound = f"; bound G + z std = {r(est['constraint_bound'])} at confidence {est['confidence']:g}" if (
            est.get("confidence") is not None) else ""
        return head + f"(delta-method std{bound}; margin {est['margin']:g})"
    return head + f"(bootstrap std, {est['bootstrap_replicates']} replicates; margin {est['margin']:g})"


def infeasible_after_first(rows: list[dict], thresholds: list[float]) -> int:
    """Iterations whose mean policy is infeasible (exactly) after the first feasible one.

    Examples:
        >>> rows = [{"exact_constraint_0": g} for g in (2.0, 0.5, 1.5, 0.9)]
        >>> infeasible_after_first(rows, [1.0])  # feasible from the 2nd row on, except the 3rd
        1
    """
    feas = [all(r[f"exact_constraint_{k}"] <= a + 1e-9 for k, a in enumerate(thresholds)) for r in rows]
    if True not in feas:
        return 0
    first = feas.index(True)
    return sum(not f for f in feas[first:])
