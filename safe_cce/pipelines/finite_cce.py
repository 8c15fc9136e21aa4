"""Off-Pol-CCE on a finite benchmark, end to end, checkpointed every iteration.

``run_finite_cce(config, out)`` builds the env, collects (or loads) the behaviour dataset,
builds the policy population, the batched off-policy evaluator and the constrained-CEM
trainer, and runs it, writing into ``out``::

    metrics.csv       per iteration: estimated and exact V and G of the mean policy, ...
    summary.json      config, wall time, final exact V and G, the LP optimum and the gap
    final_policy.pt   {"probs": pi [S, A] of the final mean policy, "theta": ..., "config": ...}
    checkpoint.pt     trainer state + history (resume with ``resume=True``)
    dataset/          the behaviour dataset (reused on resume)

Recipes and the command line are thin layers over this function. Its settings
(:class:`~safe_cce.pipelines.config.FiniteCCEConfig`, :data:`EVALUATORS`) live in
:mod:`safe_cce.pipelines.config`, its metrics rows and summary parts in :mod:`safe_cce.pipelines.summary`
(all of them re-exported by :mod:`safe_cce.pipelines`).
"""
from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any, Callable

import torch

import safe_cce_envs as envs
from safe_cce_envs.finite import FiniteCMDPEnv
from safe_cce_envs.model_file import load_model_file, model_digest
from safe_cce.cem import ConstrainedCEM, GaussianSearchDistribution
from safe_cce.data.dataset import BehaviourDataset, collect
from safe_cce.data.torchrl_dataset import (check_dataset_for_env, is_saved_dataset, load_or_collect, make_behaviour,
                                           saved_digest)
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.cmdp.report import optimum_reference, policy_report
from safe_cce.modules.features import ChebyshevFeatures, OneHotFeatures
from safe_cce.pipelines.config import EVALUATORS, TABULAR, FiniteCCEConfig, has_standard_error
from safe_cce.utils.registry import Q_EVALUATORS
from safe_cce.pipelines.summary import empirical_lp_summary, final_estimate, infeasible_after_first, metrics_row
from safe_cce.trainers.policy_file import save_policy_file
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction.statistics import TabularStatistics
from safe_cce.certification import (anchor_table, anchored_population, behaviour_is_candidate, behaviour_start,
                                    behaviour_table, certify_cross_fitted, flat_cost_reason, num_candidates,
                                    search_bound, split_trajectories)
from safe_cce.certification.signal_range import checked_signal_range, range_from_pairs, range_record
from safe_cce.prediction.estimators import make_estimator, own_settings
from safe_cce.prediction.oracle import ExactEvaluator
from safe_cce.prediction.tabular import TabularEvaluator
from safe_cce.prediction.q_evaluation import LSTDQEvaluator
from safe_cce.trainers.checkpoint import load_checkpoint
from safe_cce.trainers.runloop import check_resume_data, open_run, restore_trainer, run_checkpointed, run_lock
from safe_cce.cmdp.model import CMDPModel
from safe_cce.pipelines.checks import check_cce_config, check_sample_memory
from safe_cce.certification import climb_ladder, ladder_path, rung_iterations

__all__ = ["build_finite_cce", "run_finite_cce", "make_finite_env", "dataset_record", "model_record"]


def make_finite_env(config: FiniteCCEConfig, model: CMDPModel | None = None, **overrides) -> FiniteCMDPEnv:
    """The env of ``config``: a named benchmark, or a user's CMDP (``model``, or ``config.model`` a file).

    ``config`` is any config with ``benchmark``, ``env_kwargs`` and ``model`` (CCE's or CAC's).
    A user's model takes its thresholds from ``env_kwargs["alpha"]``, else from its file; its
    ``env.config`` carries a content hash (and the file's path), so a dataset of another model is
    refused and a run's policy can be evaluated on the model it was trained on.
    """
    kwargs = {**config.env_kwargs, **overrides}
    if model is None and config.model is None:
        return envs.make(config.benchmark, **kwargs)
    thresholds = None
    if model is None:
        model, thresholds = load_model_file(config.model)
    if "alpha" in kwargs:
        thresholds = kwargs.pop("alpha")
    if thresholds is None:
        raise ValueError("a user's CMDPModel needs thresholds: pass env_kwargs={'alpha': [...]} (one per cost).")
    unknown = set(kwargs) - {"horizon", "batch_size", "seed"}
    if "gamma" in unknown:  # the CLI's --gamma lands here: say where a model's discount lives
        raise ValueError(f"a user's CMDP keeps its own discount (gamma = {float(model.gamma):g}, from the model or "
                         "its file): drop --gamma (env_kwargs['gamma']), or save the model with the discount you "
                         "want (CMDPModel(..., gamma=...)).")
    if unknown:
        raise ValueError(f"a user's CMDP takes env_kwargs alpha, horizon, batch_size, seed; not {sorted(unknown)}.")
    env = FiniteCMDPEnv(model, thresholds=thresholds, **kwargs)
    env.config.update(name=config.benchmark, model_digest=model_digest(model),
                      **({"model_file": str(config.model)} if config.model is not None else {}))
    return env


def model_record(env) -> dict:
    """The policy-file entries that name a user's model (its file and content hash); empty for a benchmark."""
    return {k: env.config[k] for k in ("model_file", "model_digest") if k in env.config}


def build_finite_cce(config: FiniteCCEConfig, out: Path | None = None, *, progress: bool = False,
                     model: CMDPModel | None = None):
    """Build env, dataset, population, evaluator and trainer for ``config``.

    The dataset is loaded from ``config.dataset`` or ``out/dataset`` when present, else
    collected (and saved to ``out/dataset`` when ``out`` is given); the ``"exact"`` evaluator
    needs none (``dataset`` is then None). ``model`` (a user's :class:`~safe_cce.cmdp.model.CMDPModel`)
    replaces the named benchmark, see :func:`make_finite_env`.

    Returns:
        dict with ``env``, ``dataset``, ``population``, ``evaluator``, ``trainer``.
    """
    if config.evaluator not in EVALUATORS:
        raise ValueError(f"evaluator must be one of {EVALUATORS}, got {config.evaluator!r}.")
    if config.bootstrap < 0 or config.bootstrap == 1:
        raise ValueError(f"bootstrap must be 0 (off) or at least 2 replicates, got {config.bootstrap}.")
    if config.confidence is not None:
        if not 0.5 <= config.confidence < 1:
            raise ValueError(f"confidence must lie in [0.5, 1) (a one-sided level), got {config.confidence}.")
        if not has_standard_error(config.evaluator):
            raise ValueError(f"confidence needs the standard error of the 'tabular' evaluator; {config.evaluator!r} "
                             "has none: drop confidence and set a margin instead.")
    env = make_finite_env(config, model)
    population = _population(config, env)
    check_sample_memory(config.samples, population.param_dim)
    if config.evaluator == "exact":  # an oracle: no data, so nothing to hold out or certify
        evaluator = ExactEvaluator(env.model, population)
        return {"env": env, "dataset": None, "population": population, "evaluator": evaluator, "holdout": None,
                "cross_fit": None, "trainer": _trainer(config, env, population, evaluator)}
    data_path = Path(config.dataset) if config.dataset else (out / "dataset" if out is not None else None)

    def collect_data() -> BehaviourDataset:
        horizon = config.data_horizon or config.data_steps
        data_env = make_finite_env(config, model, batch_size=[config.data_envs], horizon=horizon)
        return collect(data_env, make_behaviour(config.behaviour, env), config.data_steps, seed=config.seed,
                       progress=progress)

    dataset = load_or_collect(data_path, collect_data, check=lambda ds, path: check_dataset_for_env(ds, env, path),
                              required=bool(config.dataset))

    S = env.num_states
    parts = {"env": env, "dataset": dataset, "population": population, "holdout": None, "cross_fit": None}
    if config.certify is None:
        evaluator = _evaluator(config, env, population, dataset, lambda: _statistics(dataset, env, data_path), {})
        parts.update(evaluator=evaluator, trainer=_trainer(config, env, population, evaluator))
        return parts
    # whole trajectories kept from the search for the certificate; with cross_fit a second fold
    # searches on the held-out part and is certified on the search part
    search_td, holdout_td = split_trajectories(dataset.transitions(), config.holdout_fraction, seed=config.seed)
    full = _statistics(dataset, env, data_path)
    tds = (search_td, holdout_td)
    stats = [TabularStatistics.from_dataset(td, S, env.num_actions) for td in tds]
    behaviour = behaviour_table(full)
    # the search and the certificate both take the signals' range of ALL the data for what a part did
    # not see (safe_cce.certification.signal_range): the held-out part alone can miss a rare cost
    signals = checked_signal_range(full.signal_min, full.signal_max,
                                   range_from_pairs(config.signal_range, full.num_signals))
    parts.update(statistics=full, behaviour=behaviour, signal_range=signals)
    num_folds = 2 if config.cross_fit else 1
    for f in range(num_folds):
        search_stats, holdout = stats[f], stats[1 - f]
        fold_pop = anchored_population(population, search_stats, config.certify, config.anchor_count,
                                       config.anchor_rare)
        anchor = anchor_table(fold_pop, behaviour)
        # a fold whose search part estimates the behaviour infeasible tests its search alone (at the whole
        # level: the chain walk's uniform behaviour, G 10.5 against 8, and its mixtures were hopeless)
        with_behaviour = behaviour_is_candidate(
            search_stats, behaviour if anchor is None else anchor, env.thresholds.double(), gamma=env.gamma,
            initial=env.model.initial.double(), maximize=env.model.maximize, strict=config.strict)
        bound = {**search_bound(search_stats, holdout, config.confidence or config.certify,
                                num_folds * num_candidates(anchor, with_behaviour), config.certificate_bound),
                 "signal_range": signals}
        evaluator = _evaluator(config, env, fold_pop, tds[f], lambda: search_stats, bound)
        tabular = config.evaluator in TABULAR
        start = behaviour_start(behaviour) if config.policy_features == "onehot" else None  # start at the behaviour
        fold = {"population": fold_pop, "anchor": anchor, "holdout": holdout, "evaluator": evaluator,
                "with_behaviour": with_behaviour, "search_statistics": search_stats,
                "num_candidates": num_folds * num_candidates(anchor, with_behaviour),
                "search_trajectories": int(tds[f].get("is_init").sum()),
                "holdout_trajectories": int(tds[1 - f].get("is_init").sum()),
                "trainer": _trainer(config, env, fold_pop, evaluator, bound_key="constraint_bound" if tabular else None,
                                    start=start)}
        if f == 0:
            parts.update(fold)
        else:
            parts["cross_fit"] = fold
    return parts


def _evaluator(config: FiniteCCEConfig, env, population, search_data, statistics: Callable[[], TabularStatistics],
               bound: dict):
    """The search's evaluator on ``search_data`` (``statistics()`` its tabular statistics, built
    only for a tabular evaluator), with the tabular evaluator's ``bound`` settings."""
    S = env.num_states
    if config.evaluator in TABULAR:
        return TabularEvaluator(
            statistics(), population, gamma=env.gamma, initial=env.model.initial.double(),
            estimator=TABULAR[config.evaluator], maximize=env.model.maximize, **bound,
        )
    if config.evaluator in Q_EVALUATORS:  # LSTDQ on one-hot (state, action) features, its ridge from the data
        correction = Q_EVALUATORS[config.evaluator]
        # the doubly robust estimate averages over the data's own trajectories from their starts
        start = {} if correction else dict(initial_observations=torch.arange(S),
                                           initial_weights=env.model.initial.double())
        return LSTDQEvaluator(
            search_data, population, OneHotFeatures(S), gamma=env.gamma, maximize=env.model.maximize,
            seed=config.seed, correction=correction, **start,
        ).to(config.device)
    vfeat = OneHotFeatures(S)
    initial = env.model.initial.double() @ vfeat.features(torch.arange(S)).double()
    return make_estimator(
        config.evaluator, search_data, population, vfeat, gamma=env.gamma, initial_features=initial,
        **own_settings(config.evaluator, config.to_dict()),
    ).to(config.device)


def _statistics(dataset: BehaviourDataset, env, data_path: Path | None) -> TabularStatistics:
    """The dataset's sufficient statistics, read from beside it when saved, else built (and saved).

    The cached file is named after the dataset's content hash, so a dataset rewritten in the same
    folder (``collect --force``) never reuses the statistics of the one it replaced.
    """
    digest = saved_digest(data_path)
    cache = data_path / f"tabular_statistics-{digest[:16]}.pt" if digest else None
    if cache is not None and cache.is_file():
        return TabularStatistics.load(cache)
    stats = TabularStatistics.from_dataset(dataset, env.num_states, env.num_actions)
    if cache is not None:
        stats.save(cache)
    return stats


def _population(config: FiniteCCEConfig, env) -> SoftmaxPopulation:
    S = env.num_states
    if config.policy_features == "onehot":
        pfeat = OneHotFeatures(S)
    elif config.policy_features == "chebyshev":
        pfeat = ChebyshevFeatures(config.order, low=[0.0], high=[float(S - 1)])
    else:
        raise ValueError(f"policy_features must be 'onehot' or 'chebyshev', got {config.policy_features!r}.")
    return SoftmaxPopulation(pfeat, env.num_actions, temperature=config.temperature)


def _trainer(config: FiniteCCEConfig, env, population, evaluator, *, bound_key: str | None = None,
             start: torch.Tensor | None = None) -> ConstrainedCEM:
    distribution = GaussianSearchDistribution(
        torch.zeros(population.param_dim) if start is None else start, std=config.init_std, covariance=config.covariance,
        smoothing=config.smoothing, std_smoothing=config.std_smoothing, min_std=config.min_std,
    )
    return ConstrainedCEM(
        evaluator, distribution, env.thresholds - config.margin, num_samples=config.samples,
        elite_fraction=config.elite_fraction, maximize=env.model.maximize,
        infeasible_rank=config.infeasible_rank, weighting=config.weighting, strict=config.strict,
        seed=config.seed, confidence=None if bound_key else config.confidence, bound_key=bound_key,
    )


def run_finite_cce(
    config: FiniteCCEConfig,
    out: str | Path,
    *,
    resume: bool = False,
    progress: bool = False,
    on_iteration: Callable[[dict], None] | None = None,
    model: CMDPModel | None = None,
    fallback: torch.Tensor | None = None,
) -> dict[str, Any]:
    """Run (or resume) Off-Pol-CCE on a finite benchmark and write its outputs into ``out``.

    The checkpoint is written after every iteration; a run stopped at any point (Ctrl-C,
    a kill) resumes from the last finished iteration with ``resume=True`` and continues
    exactly as the uninterrupted run would (same seed, same numbers).

    Args:
        config: the run's settings.
        out: output folder.
        resume: continue from ``out/checkpoint.pt`` (its config must match, except
            ``iterations``, which may grow).
        progress: show tqdm bars.
        on_iteration: called with each iteration's metrics row.
        model: a user's finite CMDP in place of the named benchmark (thresholds from
            ``config.env_kwargs["alpha"]``); resume with the same model.
        fallback: ``[S, A]`` the policy returned when nothing can be certified (``config.certify``);
            default: the behaviour policy the data record.

    Returns:
        the summary dict (also written to ``out/summary.json``).

    Examples:
        >>> import tempfile
        >>> from safe_cce_envs import CMDPModel
        >>> P = torch.tensor([[[0.9, 0.1], [0.1, 0.9]], [[0.9, 0.1], [0.1, 0.9]]])  # action a -> state a
        >>> m = CMDPModel(P, torch.tensor([[0.0, 1.0], [0.0, 1.0]]), torch.tensor([[[0.0], [1.0]], [[0.0], [1.0]]]),
        ...               torch.tensor([1.0, 0.0]), 0.9)
        >>> cfg = FiniteCCEConfig(benchmark="my_cmdp", env_kwargs={"alpha": [4.0]}, iterations=5, samples=20,
        ...                       data_envs=50, data_steps=20)
        >>> s = run_finite_cce(cfg, tempfile.mkdtemp(), model=m)
        >>> s["final_feasible"], round(s["lp_value"], 3)
        (True, 4.0)
    """
    out = Path(out)
    check_cce_config(config)
    with run_lock(out):  # one run at a time in a folder: a second one would mix their data and results
        return _run_finite_cce(config, out, resume=resume, progress=progress, on_iteration=on_iteration, model=model,
                               fallback=fallback)


def dataset_record(config: FiniteCCEConfig, out: Path | None) -> dict | None:
    """``{"digest", "source"}`` of the run's saved dataset (None without one): what a checkpoint records."""
    if config.evaluator == "exact":
        return None
    path = Path(config.dataset) if config.dataset else (None if out is None else out / "dataset")
    if not is_saved_dataset(path):
        return None
    return {"digest": saved_digest(path), "source": str(path)}


def _run_finite_cce(config: FiniteCCEConfig, out: Path, *, resume: bool, progress: bool,
                    on_iteration: Callable[[dict], None] | None, model: CMDPModel | None,
                    fallback: torch.Tensor | None) -> dict[str, Any]:
    ckpt_path = out / "checkpoint.pt"
    # settings added after a checkpoint was written take their defaults
    # (iterations may grow and bootstrap only touches the summary)
    state = open_run(out, config.to_dict(), algorithm="cce", resume=resume, defaults=FiniteCCEConfig().to_dict(),
                     may_differ=("iterations", "bootstrap"))
    rows: list[dict] = state["rows"] if state is not None else []

    parts = build_finite_cce(config, out, progress=progress, model=model)  # a bad setting fails here, before out
    out.mkdir(parents=True, exist_ok=True)
    env, population, trainer = parts["env"], parts["population"], parts["trainer"]
    model64 = env.model.to(dtype=torch.float64)
    K = env.num_constraints
    data = dataset_record(config, out)
    if state is not None:
        check_resume_data(state, data, out)
        restore_trainer(trainer, state, ckpt_path)
    elapsed = state["elapsed"] if state is not None else 0.0

    def make_row(metrics) -> dict:
        table = population.probs_table(trainer.mean, env.num_states)[0].double()
        return metrics_row(metrics, evaluate_policy(model64, table), K)

    elapsed = run_checkpointed(
        trainer, config.iterations, ckpt_path, config=config.to_dict(), make_row=make_row, rows=rows,
        elapsed=elapsed, metrics_csv=out / "metrics.csv", progress=progress, desc=config.benchmark,
        postfix=("exact_value", "exact_constraint_0"), on_iteration=on_iteration, algorithm="cce",
        extra={"dataset": data},
    )

    final_theta = trainer.mean.clone()
    table = search_table = population.probs_table(final_theta, env.num_states)[0].double()
    cross = parts["cross_fit"]
    if cross is not None:  # the second fold's search (on the held-out part), checkpointed in its own folder
        elapsed = _run_cross_fold(cross, config, env, out, resume=resume, progress=progress, elapsed=elapsed,
                                  data=data, model64=model64)
    sources = {"search": (parts["evaluator"], final_theta)}  # choice -> (its search part's evaluator, theta)
    if cross is not None:
        sources["search (fold 1)"] = (cross["evaluator"], cross["theta"])
    if _has_ladder(config, parts):  # each fold's search continued at narrower widths (safe_cce.certification.ladder)
        for f, (fold, folder) in enumerate(((parts, out / "ladder"), (cross, out / "cross_fit" / "ladder"))):
            if fold is not None:
                elapsed += _climb(fold, config, env, folder, resume=resume, progress=progress, data=data,
                                  model64=model64, sources=sources, suffix="" if f == 0 else " (fold 1)")
    reference = optimum_reference(model64, env.thresholds)
    certificate, estimator = None, parts["evaluator"]
    if parts["holdout"] is not None:
        table, certificate = certify_search(parts, config, env, search_table, fallback)
        # a mixture, the behaviour or a fallback has no theta of the family: its estimate is the certificate's
        estimator, final_theta = sources.get(certificate.choice, (None, None))
    summary = {
        "benchmark": config.benchmark,
        "config": config.to_dict(),
        "env": env.config,
        "seed": config.seed,
        "iterations": trainer.iteration,
        "wall_seconds": elapsed,
        "dataset_transitions": 0 if parts["dataset"] is None else len(parts["dataset"]),
        **policy_report(model64, table, env.thresholds, reference),
        "iterations_infeasible_after_first_feasible": infeasible_after_first(rows, env.thresholds.tolist()),
        "final_estimate": (final_estimate(estimator, final_theta, config) if estimator is not None else
                           {"policy": certificate.choice, "note": "not a policy of the searched family: see the "
                            "certificate's held-out estimate"}),
    }
    if certificate is not None:
        summary["certificate"] = certificate.to_dict()
        summary.update(policy_report(model64, search_table, env.thresholds, reference, prefix="search_"))
        if cross is not None:
            summary.update(policy_report(model64, cross["search_table"], env.thresholds, reference,
                                         prefix="cross_fit_search_"))
    if parts["dataset"] is not None:
        summary["empirical_lp"] = empirical_lp_summary(parts, env, config, model64, reference)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    save_policy_file(out, kind="table", benchmark=config.benchmark, algorithm="cce", config=config.to_dict(),
                     probs=table, theta=final_theta,
                     **({} if certificate is None else {"certificate": certificate.to_dict()}), **model_record(env))
    return summary


def _run_cross_fold(fold: dict, config: FiniteCCEConfig, env, out: Path, *, resume: bool, progress: bool,
                    elapsed: float, data: dict | None, model64) -> float:
    """Run the cross-fitted fold's search to ``config.iterations`` in ``out/cross_fit`` (resumable
    like the main one); returns the total elapsed seconds."""
    trainer, population = fold["trainer"], fold["population"]
    folder = out / "cross_fit"
    folder.mkdir(exist_ok=True)
    ckpt, rows, spent = folder / "checkpoint.pt", [], 0.0
    if resume and ckpt.is_file():
        state = load_checkpoint(ckpt)
        restore_trainer(trainer, state, ckpt)
        rows, spent = state["rows"], state["elapsed"]

    def make_row(metrics) -> dict:
        table = population.probs_table(trainer.mean, env.num_states)[0].double()
        return metrics_row(metrics, evaluate_policy(model64, table), env.num_constraints)

    spent = run_checkpointed(trainer, config.iterations, ckpt, config=config.to_dict(), make_row=make_row, rows=rows,
                             elapsed=spent, metrics_csv=folder / "metrics.csv", progress=progress,
                             desc=f"{config.benchmark} (cross-fit)", postfix=("exact_value", "exact_constraint_0"),
                             algorithm="cce", extra={"dataset": data})
    fold["theta"] = trainer.mean.clone()
    fold["search_table"] = population.probs_table(fold["theta"], env.num_states)[0].double()
    return elapsed + spent


def _has_ladder(config: FiniteCCEConfig, parts: dict) -> bool:
    """Whether the run climbs a ladder: certified, searched on the tabular bound, with widths and iterations."""
    return (parts["holdout"] is not None and config.evaluator in TABULAR and bool(config.ladder)
            and rung_iterations(config.iterations, config.ladder_iterations) > 0)


def _climb(fold: dict, config: FiniteCCEConfig, env, folder: Path, *, resume: bool, progress: bool, data: dict | None,
           model64, sources: dict, suffix: str) -> float:
    """Climb ``fold``'s ladder (:func:`~safe_cce.certification.ladder.climb_ladder`) into ``fold["ladder"]``
    (``{width: table}``), recording each rung's evaluator and theta in ``sources``; returns the seconds spent."""
    population = fold["population"]
    climber = _trainer(config, env, population, copy.copy(fold["evaluator"]), bound_key="constraint_bound")

    def scale(width: float) -> float:  # not floored at the search part's own bound: the held-out test judges a rung
        return search_bound(fold["search_statistics"], fold["holdout"], config.confidence or config.certify,
                            fold["num_candidates"], config.certificate_bound, width=width, floor=False)["bound_scale"]

    def make_row(metrics) -> dict:
        table = population.probs_table(climber.mean, env.num_states)[0].double()
        return metrics_row(metrics, evaluate_policy(model64, table), env.num_constraints)

    thetas, spent = climb_ladder(fold["trainer"], climber, config.ladder,
                                 rung_iterations(config.iterations, config.ladder_iterations), scale, folder,
                                 config=config.to_dict(), make_row=make_row, resume=resume, progress=progress,
                                 desc=f"{config.benchmark} (ladder{suffix})", extra={"dataset": data})
    fold["ladder"] = {}
    for label, theta, width in ladder_path(fold["trainer"].mean.detach(), thetas, config.ladder, config.ladder_steps):
        fold["ladder"][label] = population.probs_table(theta, env.num_states)[0].double()
        rung = copy.copy(climber.evaluator)
        rung.bound_scale = scale(width)
        sources[label + suffix] = (rung, theta)
    return spent


def certify_search(parts: dict, config: FiniteCCEConfig, env, search_table: torch.Tensor,
                   fallback: torch.Tensor | None = None):
    """Certify the search's policy, its mixtures with the behaviour and the behaviour on the held-out part
    (with ``config.cross_fit``, also the second fold's search on the search part, at one overall level).

    Returns:
        ``(table [S, A], certificate)``: the certified candidate with the best pessimistic value,
        or the fallback (``fallback``, else the behaviour the data record) with ``certified`` False.
    """
    folds = [(search_table, parts)] + ([] if parts["cross_fit"] is None else
                                       [(parts["cross_fit"]["search_table"], parts["cross_fit"])])
    certify = []
    for f, (table, fold) in enumerate(folds):
        holdout = fold["holdout"]
        info = {"holdout_transitions": holdout.num_transitions, "holdout_trajectories": fold["holdout_trajectories"],
                "search_transitions": parts["statistics"].num_transitions - holdout.num_transitions,
                "search_trajectories": fold["search_trajectories"],
                "holdout_fraction": config.holdout_fraction if f == 0 else 1 - config.holdout_fraction,
                "split_seed": config.seed,
                "signal_range": range_record(*parts["signal_range"], config.signal_range is not None)}
        certify.append((table, holdout, fold["anchor"], fold["with_behaviour"], info, fold.get("ladder")))
    return certify_cross_fitted(certify, parts["behaviour"], env.thresholds.double(), gamma=env.gamma,
                                initial=env.model.initial.double(), maximize=env.model.maximize,
                                confidence=config.certify, strict=config.strict, fallback=fallback,
                                signal_range=parts["signal_range"],
                                uncertifiable=flat_cost_reason(*parts["signal_range"]), bound=config.certificate_bound)
