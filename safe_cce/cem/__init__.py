"""Constrained cross-entropy search (Off-Pol-CCE, Algorithms 1-2).

- :func:`select_elites` / :func:`elite_weights`: Algorithm 2 and the elite weighting.
- :class:`GaussianSearchDistribution`: the search distribution and its refit.
- :mod:`~safe_cce.cem.schedules`: ``rho_j`` and ``n_j`` schedules.
- :class:`ConstrainedCEM`: the trainer (``step``, ``run``, ``state_dict``).
"""
from __future__ import annotations

from .distribution import GaussianSearchDistribution
from .schedules import as_schedule, constant, geometric, linear
from .selection import EliteSelection, constraint_violation, elite_count, elite_weights, select_elites
from .trainer import ConstrainedCEM

__all__ = [
    "ConstrainedCEM",
    "EliteSelection",
    "GaussianSearchDistribution",
    "as_schedule",
    "constant",
    "constraint_violation",
    "elite_count",
    "elite_weights",
    "geometric",
    "linear",
    "select_elites",
]
