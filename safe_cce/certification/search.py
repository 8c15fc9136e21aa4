"""Certified constrained CEM on any tabular dataset: data in, a certified policy (or a said fallback) out.

:func:`certified_tabular_cce` is the certified pipeline of :func:`safe_cce.pipelines.run_finite_cce`
without a benchmark: for data a user collected on a problem of their own (a gymnasium env through
torchrl, states as indices), it splits the trajectories, searches on one part over the
behaviour-anchored softmax family with the certificate's bound, and certifies on the other;
with ``cross_fit`` it also searches on the other part and certifies that search on the first
(:func:`~safe_cce.certification.certify_folds`), returning the better certified of the two.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import torch

from safe_cce.cem import ConstrainedCEM, GaussianSearchDistribution
from safe_cce.certification.behaviour import (BehaviourAnchoredPopulation, behaviour_start, behaviour_table,
                                             default_anchor_count)
from safe_cce.certification.certificate import (MIXTURE_WEIGHTS, Certificate, behaviour_is_candidate,
                                                candidate_level, certify_folds, certify_tables, mixture_candidates,
                                                rung_kwargs)
from safe_cce.certification.ladder import (check_ladder, check_ladder_steps, climb_ladder, ladder_path,
                                           rung_iterations, rung_label)
from safe_cce.certification.signal_range import checked_signal_range, flat_cost_reason, range_record
from safe_cce.certification.split import split_trajectories
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction.statistics import TabularStatistics, as_transitions
from safe_cce.prediction.tabular import TabularEvaluator

__all__ = ["CertifiedResult", "certified_tabular_cce", "anchored_population", "search_bound",
           "certify_search_policy", "certify_cross_fitted", "anchor_table", "num_candidates", "ladder_rungs"]


@dataclass
class CertifiedResult:
    """What :func:`certified_tabular_cce` returns.

    Attributes:
        policy: ``[S, A]`` the returned policy (certified, or the fallback).
        certificate: the held-out :class:`~safe_cce.certification.Certificate`.
        search_policy: ``[S, A]`` the search's own policy (before certification; with
            ``cross_fit``, the first fold's).
        trainer: the constrained-CEM trainer (its history, its state; the first fold's).
        folds: with ``cross_fit``, ``(search_policy, trainer)`` of every fold (the first one
            included); else empty.
    """

    policy: torch.Tensor
    certificate: Certificate
    search_policy: torch.Tensor
    trainer: ConstrainedCEM
    folds: list = field(default_factory=list)


def certified_tabular_cce(data, num_states: int, num_actions: int, thresholds, *, gamma: float,
                          initial: torch.Tensor | None = None, maximize: bool = True, confidence: float = 0.99,
                          holdout_fraction: float = 0.5, anchor_count: int | None = None, anchor_rare: str = "keep",
                          iterations: int = 100,
                          samples: int = 200, elite_fraction: float = 0.1, seed: int = 0,
                          fallback: torch.Tensor | None = None, keys=None, cross_fit: bool = False,
                          signal_range=None, ladder=(1.0, 0.5), ladder_iterations: int | None = None,
                          ladder_steps: int = 7,
                          **cem_kwargs) -> CertifiedResult:
    """Search on part of the trajectories, certify on the rest, and return a certified policy or the fallback.

    Args:
        data: the behaviour data (any form :func:`~safe_cce.prediction.statistics.as_transitions`
            reads: a dataset, a TorchRL replay buffer, a transitions TensorDict), state indices as
            observations, with ``behaviour_prob`` and ``is_init``.
        num_states, num_actions: S and A.
        thresholds: ``[K]`` alpha.

    Keyword Args:
        gamma: the discount.
        initial: ``[S]`` start distribution (None: the data's trajectory starts).
        maximize: whether the objective is maximised.
        confidence: the level of the search's bound and of the certificate.
        holdout_fraction: the share of trajectories held out for the certificate.
        anchor_count: SPIBB's ``N_wedge`` (None: :func:`default_anchor_count`; 0: no anchoring).
        anchor_rare: what the anchored pairs get (:func:`anchored_population`).
        iterations, samples, elite_fraction, seed: the search (CEM); ``cem_kwargs`` go to
            :class:`~safe_cce.cem.ConstrainedCEM` (e.g. ``weighting="rank"``).
        fallback: ``[S, A]`` returned when nothing is certified (default: the recorded behaviour).
        keys: a :class:`~safe_cce.data.keys.DatasetKeys` for data with other key names.
        cross_fit: also search on the held-out part and certify that search on the search part
            (:func:`~safe_cce.certification.certify_folds`: each candidate certified on the part
            its search never saw, the two folds sharing ``1 - confidence``); the better certified
            candidate of the two folds is returned. Twice the search time. With or without it, a
            fold whose search part estimates the behaviour (as the family holds it) infeasible
            tests its search's policy alone (:func:`~safe_cce.certification.behaviour_is_candidate`),
            so the level is not spent on hopeless mixtures.
        signal_range: ``(low, high)``, each ``[1 + K]`` (reward, then costs): the one-step signals'
            range known beforehand (a cost indicator's 0 and 1), checked to hold the data's. Default:
            the range of ALL the data, which the search and the certificate both take for what the
            data did not see (:mod:`~safe_cce.certification.signal_range`); a cost the data never
            show varying then certifies nothing.
        ladder: widths at which each search, once done, continues ``ladder_iterations`` more (its rungs,
            :mod:`~safe_cce.certification.ladder`), tested in order after every candidate is certified;
            ``()`` for none.
        ladder_iterations: per rung; None: a fifth of ``iterations``; 0: no ladder.
        ladder_steps: policies tested on the straight line between consecutive rungs (and from the
            search's end to the first), :func:`~safe_cce.certification.ladder.ladder_path`.

    Returns:
        :class:`CertifiedResult`.

    Examples:
        >>> import safe_cce_envs as envs
        >>> from safe_cce.data import UniformBehaviour, collect
        >>> env = envs.ThresholdMDP(batch_size=[200], horizon=50)
        >>> data = collect(env, UniformBehaviour(4), 50, seed=0)
        >>> res = certified_tabular_cce(data, 400, 4, [0.0], gamma=0.9, initial=env.model.initial, iterations=10)
        >>> res.certificate.certified, res.policy.shape
        (True, torch.Size([400, 4]))
    """
    td = as_transitions(data, keys)
    S, A = int(num_states), int(num_actions)
    ladder, ladder_steps = check_ladder(ladder), check_ladder_steps(ladder_steps)
    search_td, holdout_td = split_trajectories(td, holdout_fraction, seed=seed)
    parts = [TabularStatistics.from_dataset(search_td, S, A), TabularStatistics.from_dataset(holdout_td, S, A)]
    trajectories = [int(search_td.get("is_init").sum()), int(holdout_td.get("is_init").sum())]
    alpha = torch.as_tensor(thresholds, dtype=torch.float64).reshape(-1)
    if initial is not None:
        initial = torch.as_tensor(initial, dtype=torch.float64)
    full = parts[0].merge(parts[1])
    signals = checked_signal_range(full.signal_min, full.signal_max, signal_range)
    behaviour = behaviour_table(full)
    num_folds = 2 if cross_fit else 1
    folds, certify = [], []
    for f in range(num_folds):  # fold f searches on part f and is certified on the other part
        search, holdout = parts[f], parts[1 - f]
        population = anchored_population(SoftmaxPopulation(OneHotFeatures(S), A), search, confidence, anchor_count,
                                         anchor_rare)
        anchor = anchor_table(population, behaviour)
        with_behaviour = behaviour_is_candidate(search, behaviour if anchor is None else anchor, alpha,
                                                gamma=gamma, initial=initial, maximize=maximize)
        num = num_folds * num_candidates(anchor, with_behaviour)
        evaluator = TabularEvaluator(search, population, gamma=gamma, initial=initial, maximize=maximize,
                                     signal_range=signals, **search_bound(search, holdout, confidence, num))

        def make_trainer(ev):
            return ConstrainedCEM(ev, GaussianSearchDistribution(behaviour_start(behaviour), covariance="diagonal"),
                                  alpha.float(), num_samples=samples, elite_fraction=elite_fraction,
                                  maximize=maximize, seed=seed, bound_key="constraint_bound", **cem_kwargs)

        trainer = make_trainer(evaluator)
        trainer.run(iterations)
        search_policy = population.probs_table(trainer.mean[None].double(), S)[0]
        folds.append((search_policy, trainer))
        rungs, per_rung = {}, rung_iterations(iterations, ladder_iterations) if ladder else 0
        if per_rung:
            thetas, _ = climb_ladder(trainer, make_trainer(copy.copy(evaluator)), list(ladder), per_rung,
                                     lambda w: search_bound(search, holdout, confidence, num, width=w,
                                                            floor=False)["bound_scale"])
            rungs = {label: population.probs_table(t[None].double(), S)[0]
                     for label, t, _ in ladder_path(trainer.mean.detach(), thetas, ladder, ladder_steps)}
        certify.append((search_policy, holdout, anchor, with_behaviour,
                        {"holdout_transitions": holdout.num_transitions, "search_transitions": search.num_transitions,
                         "holdout_trajectories": trajectories[1 - f], "search_trajectories": trajectories[f],
                         "holdout_fraction": holdout_fraction if f == 0 else 1 - holdout_fraction,
                         "split_seed": seed,
                         "signal_range": range_record(*signals, signal_range is not None)}, rungs))
    policy, cert = certify_cross_fitted(certify, behaviour, alpha, gamma=gamma, initial=initial, maximize=maximize,
                                        confidence=confidence, fallback=fallback, signal_range=signals,
                                        uncertifiable=flat_cost_reason(*signals) if signal_range is None else None)
    search_policy, trainer = folds[0]
    return CertifiedResult(policy, cert, search_policy, trainer, folds if cross_fit else [])


def anchored_population(population, search: TabularStatistics, confidence: float, anchor_count: int | None = None,
                        rare: str = "keep"):
    """``population`` anchored to the behaviour where the search data are thin (SPIBB), or as is.

    Args:
        population: the search's family.
        search: the statistics of the search part.
        confidence: the certificate's level (sets the default count).
        anchor_count: SPIBB's ``N_wedge``; None: :func:`default_anchor_count`; 0: no anchoring.
        rare: what the anchored pairs get (:class:`BehaviourAnchoredPopulation`): ``"drop"`` (0
            where the state has a well-visited action), ``"at_most"`` (searched between 0 and the
            behaviour's probability) or ``"keep"`` (the behaviour's probability).
    """
    count = anchor_count
    if count is None:
        count = default_anchor_count(search.num_states * search.num_actions, search.num_signals, confidence)
    if int(count) == 0:
        return population
    return BehaviourAnchoredPopulation(population, behaviour_table(search), search.pair_count(), int(count), rare=rare)


def anchor_table(population, behaviour: torch.Tensor) -> torch.Tensor | None:
    """``[S, A]`` the behaviour as the anchored family holds it (its rare pairs dropped), or None
    when the family holds the behaviour as it is (no anchoring, ``rare="keep"`` or ``"at_most"``)."""
    if not isinstance(population, BehaviourAnchoredPopulation) or population.rare != "drop":
        return None
    return population.probs_table(behaviour_start(behaviour, torch.float64)[None], behaviour.shape[0])[0]


def search_bound(search: TabularStatistics, holdout: TabularStatistics, confidence: float,
                 num_candidates: int = len(MIXTURE_WEIGHTS) + 1, bound: str = "certificate",
                 width: float = 1.5, floor: bool = True) -> dict:
    """The :class:`~safe_cce.prediction.TabularEvaluator` settings of a search that predicts the
    held-out test: the certificate's bound at the level the search's policy is first tested at
    (Bonferroni's; Holm's step-down, :func:`~safe_cce.certification.certify_tables`, may test it
    again higher once the safer candidates pass), widened by ``1.5 sqrt(T_search / T_holdout)`` (its
    width scales as ``1 / sqrt(T)``, and half as much again for the optimism of a selection).
    Predicting Holm's last step instead (the whole level) moved the threshold MDP's seeds 0-4 from
    99.0 / 99.1 / 99.1 / 99.0 / 99.1% to 98.5 / 99.2 / 99.2 / 99.1 / 99.2% of the optimum and the
    data-scarce benchmark at 1000 trajectories (seeds 0-9) from 0.974 to 0.973 of V*: no gain. ``bound``: the
    held-out bound the prediction is of (:data:`~safe_cce.certification.certificate.CERTIFICATE_BOUNDS`);
    ``width``: the factor (1.5), which the ladder's rungs narrow (:mod:`~safe_cce.certification.ladder`);
    ``floor``: the scale is at least 1, the search part's own bound at that level (the search's; a rung,
    which only the held-out test judges, goes below it, to 0 at width 0: the search part's estimate)."""
    scale = float(width) * math.sqrt(search.num_transitions / holdout.num_transitions)
    if floor:
        scale = max(1.0, scale)
    return dict(bound=bound, confidence=candidate_level(confidence, num_candidates), bound_scale=scale)


def num_candidates(anchor: torch.Tensor | None, with_behaviour: bool = True) -> int:
    """How many candidates :func:`certify_search_policy` tests (the first level of Holm's step-down,
    Bonferroni's): the search's policy alone when the behaviour is no candidate
    (:func:`~safe_cce.certification.behaviour_is_candidate`)."""
    if not with_behaviour:
        return 1
    return len(MIXTURE_WEIGHTS) + 1 + (anchor is not None)


def certify_search_policy(search_policy: torch.Tensor, behaviour: torch.Tensor, holdout: TabularStatistics,
                          thresholds, *, gamma: float, initial: torch.Tensor | None, maximize: bool,
                          confidence: float, strict: bool = False, fallback: torch.Tensor | None = None,
                          data_info: dict | None = None, anchor: torch.Tensor | None = None,
                          with_behaviour: bool = True, signal_range=None,
                          uncertifiable: str | None = None, bound: str = "certificate",
                          ladder: dict | None = None) -> tuple[torch.Tensor, Certificate]:
    """Certify the search's policy, its mixtures with the behaviour (or with ``anchor``, the behaviour
    as the anchored family holds it, :func:`anchor_table`), ``anchor`` and the behaviour on the held-out
    part (:func:`~safe_cce.certification.certify_tables`); returns ``(table [S, A], certificate)``.
    With ``with_behaviour`` False the search's policy is the only candidate and the behaviour a
    reference (:func:`~safe_cce.certification.behaviour_is_candidate`). ``signal_range`` and
    ``uncertifiable``: as :func:`~safe_cce.certification.certify_tables` (the range of all the data,
    :mod:`~safe_cce.certification.signal_range`); ``bound``: the held-out bound, as there; ``ladder``:
    ``{width or label: table [S, A]}`` the search continued at each narrower predicted width and the path
    between them (:func:`ladder_rungs`), tested after every candidate passes (``certify_tables(rungs=...)``)."""
    tables, labels = _candidates(search_policy, behaviour, anchor, with_behaviour)
    return certify_tables(tables, labels, holdout, thresholds, gamma=gamma, initial=initial, maximize=maximize,
                          confidence=confidence, strict=strict, fallback=fallback,
                          fallback_label="behaviour policy" if fallback is None else "your fallback policy",
                          data_info=data_info, reference=not with_behaviour, signal_range=signal_range,
                          uncertifiable=uncertifiable, bound=bound, **rung_kwargs(ladder_rungs(ladder)))


def ladder_rungs(ladder: dict | None) -> tuple[torch.Tensor, list[str]] | None:
    """``(tables [L, S, A], labels)`` of a ladder ``{width or label: table}`` in its order (None for none): a
    width is named by :func:`~safe_cce.certification.ladder.rung_label`, a label (a point of
    :func:`~safe_cce.certification.ladder.ladder_path`) as it is.

    Examples:
        >>> t, labels = ladder_rungs({1.25: torch.eye(2), 1.0: torch.eye(2)})
        >>> t.shape, labels
        (torch.Size([2, 2, 2]), ['search at width 1.25', 'search at width 1'])
    """
    if not ladder:
        return None
    return (torch.stack([t.double() for t in ladder.values()]),
            [w if isinstance(w, str) else rung_label(w) for w in ladder])


def _candidates(search_policy, behaviour, anchor, with_behaviour: bool):
    if with_behaviour:
        return mixture_candidates(search_policy, behaviour, anchor=anchor)
    return mixture_candidates(search_policy, behaviour, weights=(1.0,))  # [search, behaviour (the reference)]


def certify_cross_fitted(folds, behaviour: torch.Tensor, thresholds, *, gamma: float, initial: torch.Tensor | None,
                         maximize: bool, confidence: float, strict: bool = False,
                         fallback: torch.Tensor | None = None, signal_range=None,
                         uncertifiable: str | None = None, bound: str = "certificate") -> tuple[torch.Tensor, Certificate]:
    """:func:`certify_search_policy` of several searches at one overall level (:func:`~safe_cce.certification.certify_folds`).

    Args:
        folds: ``(search_policy [S, A], holdout statistics, anchor or None, with_behaviour, data_info)``
            per fold: each search's policy, the part of the data that search never saw, the
            behaviour as its anchored family holds it (:func:`anchor_table`), whether the behaviour
            and its mixtures are candidates (:func:`~safe_cce.certification.behaviour_is_candidate`
            on the search part) and the sizes of its parts; a sixth entry, the fold's ladder
            ``{width: table}`` (:func:`certify_search_policy`), may follow.
        behaviour, thresholds, gamma, initial, maximize, confidence, strict, fallback, signal_range,
            uncertifiable, bound: as :func:`certify_search_policy`.

    Returns:
        ``(table [S, A], certificate)``.
    """
    candidates, infos, references, ladders = [], [], [], []
    for search_policy, holdout, anchor, with_behaviour, info, *ladder in folds:
        tables, labels = _candidates(search_policy, behaviour, anchor, with_behaviour)
        candidates.append((tables, labels, holdout))
        infos.append(info)
        references.append(not with_behaviour)
        ladders.append(ladder_rungs(ladder[0] if ladder else None))
    return certify_folds(candidates, thresholds, gamma=gamma, initial=initial, maximize=maximize,
                         confidence=confidence, strict=strict, fallback=fallback,
                         fallback_label="behaviour policy" if fallback is None else "your fallback policy",
                         data_info=infos, references=references, signal_range=signal_range,
                         uncertifiable=uncertifiable, bound=bound, rungs=ladders)
