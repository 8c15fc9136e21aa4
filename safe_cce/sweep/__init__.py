"""Sweeps: a grid benchmark x method x threshold x config fields x seed of pipeline runs, on one
machine or a Ray cluster, and the results over seeds.

- :mod:`~safe_cce.sweep.spec`: :class:`SweepSpec` (the grid, from flags or JSON) and its trials;
- :mod:`~safe_cce.sweep.methods`: method names -> pipelines (``cce-<evaluator>``, ``cac``,
  ``empirical-lp``) and each trial's config;
- :mod:`~safe_cce.sweep.engine`: :func:`run_trial` (skip / resume / record a failure) and
  :func:`run_sweep` (``engine="local"`` or ``"ray"``);
- :mod:`~safe_cce.sweep.results`: trials.csv, results.csv, results.md and the PNGs;
- :mod:`~safe_cce.sweep.cli`: ``python -m safe_cce.sweep`` and ``safe-cce sweep``.

Examples:
    >>> from safe_cce.sweep import SweepSpec, expand
    >>> trials = expand(SweepSpec(["random_mdp"], ["cce-etd", "cac"], seeds=[0, 1], thresholds=[0.0, 1.0]))
    >>> len(trials), trials[0].key
    (8, 'random_mdp/cce-etd/alpha=0/seed=0')
"""
from __future__ import annotations

from safe_cce.sweep.engine import ENGINES, run_sweep, run_trial
from safe_cce.sweep.methods import method_names
from safe_cce.sweep.spec import SweepSpec, Trial, expand, load_spec

__all__ = ["SweepSpec", "Trial", "expand", "load_spec", "run_sweep", "run_trial", "method_names", "ENGINES"]
