"""Certified offline policy improvement: split the data, search on one part, certify on the other.

* :mod:`~safe_cce.certification.split`: whole trajectories to the search or the held-out part;
* :mod:`~safe_cce.certification.behaviour`: the behaviour policy the data record, and the SPIBB
  search space anchored to it where data are thin;
* :mod:`~safe_cce.certification.certificate`: the held-out certificate of the candidates and
  the fallback when none holds, and of several cross-fitted folds at one level;
* :mod:`~safe_cce.certification.signal_range`: the one-step signal range every bound takes (all
  the data's, or a known one), and when a cost that never varies certifies nothing;
* :mod:`~safe_cce.certification.ladder`: the search continued at narrower predicted widths, its
  rungs and the straight path between them tested after the candidates in a fixed sequence;
* :mod:`~safe_cce.certification.search`: all of it on any tabular dataset
  (:func:`certified_tabular_cce`: data in, a certified policy or a said fallback out).
"""
from safe_cce.certification.behaviour import (RARE_PAIRS, BehaviourAnchoredPopulation, behaviour_parameters,
                                             behaviour_start, behaviour_table, default_anchor_count,
                                             reproduces_behaviour, solve_linear_behaviour)
from safe_cce.certification.certificate import (MIXTURE_WEIGHTS, PROCEDURES, Certificate, behaviour_is_candidate,
                                                candidate_level, certify_folds, certify_tables, describe_certificate,
                                                holm_step_down, mixture_candidates)
from safe_cce.certification.ladder import climb_ladder, ladder_path, rung_iterations
from safe_cce.certification.search import (CertifiedResult, anchor_table, anchored_population,
                                           certified_tabular_cce, certify_cross_fitted, certify_search_policy,
                                           ladder_rungs, num_candidates, search_bound)
from safe_cce.certification.signal_range import checked_signal_range, flat_cost_reason
from safe_cce.certification.split import split_trajectories, trajectory_ids

__all__ = ["CertifiedResult", "certified_tabular_cce", "anchored_population", "anchor_table", "behaviour_start",
           "certify_search_policy", "certify_cross_fitted", "num_candidates", "search_bound",
           "BehaviourAnchoredPopulation", "behaviour_parameters", "behaviour_table", "reproduces_behaviour",
           "solve_linear_behaviour",
           "default_anchor_count", "RARE_PAIRS", "Certificate",
           "behaviour_is_candidate", "candidate_level", "certify_folds", "certify_tables", "describe_certificate",
           "mixture_candidates", "MIXTURE_WEIGHTS", "PROCEDURES", "holm_step_down", "split_trajectories",
           "trajectory_ids", "checked_signal_range", "flat_cost_reason", "climb_ladder", "rung_iterations",
           "ladder_path", "ladder_rungs"]
