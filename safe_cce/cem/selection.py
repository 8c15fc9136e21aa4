"""Constrained elite selection (Algorithm 2 of Off-Pol-CCE) and elite weights.

Reference:
    Padakandla, Prabuchandran, Ganguly, Bhatnagar, "Data Efficient Safe Reinforcement
    Learning", IEEE SMC 2022, Algorithm 2 (POLICY_UPDATE).
    Wen, Topcu, "Constrained Cross-Entropy Method for Safe Reinforcement Learning",
    NeurIPS 2018 (least-violation ranking of infeasible samples).
"""
from __future__ import annotations

import math
from typing import Literal, NamedTuple, Sequence

import torch

__all__ = ["EliteSelection", "select_elites", "elite_weights", "elite_count", "constraint_violation"]

InfeasibleRank = Literal["objective", "violation"]
WeightScheme = Literal["uniform", "value", "rank"]

# Added before flooring rho * n so that, e.g., 0.29 * 100 = 28.999999999999996 gives 29.
_FLOOR_SLACK = 1e-9


class EliteSelection(NamedTuple):
    """Result of :func:`select_elites`.

    Attributes:
        indices: ``[E]`` int64 indices of the elites into the sample batch, best first.
        feasible: ``[N]`` bool mask of the samples meeting every constraint.
        num_feasible: 0-dim int64 tensor, ``feasible.sum()`` (the paper's ``m_j``).
        violation: ``[N]`` scaled total violation ``sum_k max(0, G_k - alpha_k) / scale_k``.
    """

    indices: torch.Tensor
    feasible: torch.Tensor
    num_feasible: torch.Tensor
    violation: torch.Tensor


def elite_count(num_samples: int, elite_fraction: float) -> int:
    """The paper's elite-set size ``E = floor(rho * n)``, at least 1.

    Args:
        num_samples: ``n_j``, the number of samples drawn this iteration.
        elite_fraction: ``rho_j`` in ``(0, 1]``.

    Returns:
        ``max(1, floor(rho * n))`` (a tiny slack absorbs float round-off in ``rho * n``).

    Examples:
        >>> elite_count(10, 0.2), elite_count(100, 0.29), elite_count(11, 0.01)
        (2, 29, 1)
    """
    if not 0.0 < elite_fraction <= 1.0:
        raise ValueError(f"elite_fraction (rho) must lie in (0, 1], got {elite_fraction}.")
    return max(1, math.floor(num_samples * elite_fraction + _FLOOR_SLACK))


def _as_thresholds(thresholds, num_constraints: int, like: torch.Tensor) -> torch.Tensor:
    alpha = torch.as_tensor(thresholds, dtype=like.dtype, device=like.device)
    if alpha.dim() == 0 and num_constraints == 1:
        alpha = alpha.reshape(1)
    if alpha.dim() != 1 or alpha.shape[0] != num_constraints:
        raise ValueError(
            f"thresholds must have shape [K] with K = {num_constraints} (the constraint's last "
            f"dimension); got shape {tuple(alpha.shape)}."
        )
    if torch.isnan(alpha).any():
        raise ValueError("thresholds contain NaN.")
    return alpha


def constraint_violation(
    constraint: torch.Tensor, thresholds: torch.Tensor, scale: torch.Tensor | None = None
) -> torch.Tensor:
    """Scaled total violation ``sum_k max(0, G_k - alpha_k) / scale_k``.

    Args:
        constraint: ``[N, K]`` constraint estimates ``G``.
        thresholds: ``[K]`` thresholds ``alpha``.
        scale: ``[K]`` positive per-constraint scales; default ``max(|alpha_k|, 1)``, which
            makes violations of constraints with very different magnitudes comparable
            while never amplifying a constraint whose threshold is near zero.

    Returns:
        ``[N]`` non-negative violations (0 for samples with ``G <= alpha``).
    """
    if scale is None:
        scale = thresholds.abs().clamp_min(1.0)
    else:
        scale = torch.as_tensor(scale, dtype=constraint.dtype, device=constraint.device)
        if scale.shape != thresholds.shape or not (scale > 0).all():
            raise ValueError(f"violation_scale must be positive with shape {tuple(thresholds.shape)}.")
    return ((constraint - thresholds).clamp_min(0.0) / scale).sum(-1)


def select_elites(
    value: torch.Tensor,
    constraint: torch.Tensor,
    thresholds: torch.Tensor | Sequence[float] | float,
    num_elites: int,
    *,
    maximize: bool = True,
    infeasible_rank: InfeasibleRank = "objective",
    strict: bool = True,
    violation_scale: torch.Tensor | None = None,
) -> EliteSelection:
    """Pick the elite set of one constrained-CEM iteration (Algorithm 2).

    With ``m`` feasible samples (``G_k < alpha_k`` for every ``k``) and ``E = num_elites``:
    if ``m >= E`` the elites are the ``E`` feasible samples with the best objective;
    otherwise they are all ``m`` feasible samples followed by the ``E - m`` best infeasible
    ones, ranked by objective (``"objective"``, the paper) or by least scaled violation
    (``"violation"``, Wen & Topcu 2018; ties in violation broken by objective).
    The whole ranking is a chain of stable sorts, so ties go to the lower sample index.

    Args:
        value: ``[N]`` objective estimates ``V``.
        constraint: ``[N, K]`` constraint estimates ``G`` (``[N]`` is read as ``K = 1``).
        thresholds: ``[K]`` thresholds ``alpha`` (a scalar is accepted when ``K = 1``).
        num_elites: ``E`` in ``[1, N]``, e.g. :func:`elite_count`.

    Keyword Args:
        maximize: whether a larger objective is better. ``False`` ranks by ascending ``V``
            (e.g. a cost-to-go); no sign flip leaks into the outputs.
        infeasible_rank: ``"objective"`` or ``"violation"``, how deficient elite sets are
            topped up.
        strict: feasibility is ``G < alpha`` (the paper) if True, ``G <= alpha`` otherwise.
        violation_scale: ``[K]`` per-constraint scales for the violation; default
            ``max(|alpha_k|, 1)``.

    Returns:
        :class:`EliteSelection` ``(indices [E], feasible [N], num_feasible [], violation [N])``.

    Examples:
        >>> j = torch.arange(1.0, 11.0)  # the paper's 10-policy example: V = j, G = j - 10
        >>> sel = select_elites(j, (j - 10)[:, None], torch.tensor([-3.0]), 2)
        >>> (j[sel.indices].tolist(), int(sel.num_feasible))
        ([6.0, 5.0], 6)
    """
    if not isinstance(value, torch.Tensor) or value.dim() != 1:
        raise ValueError(f"value must be a 1-D tensor [N]; got {getattr(value, 'shape', type(value))}.")
    n = value.shape[0]
    if not isinstance(constraint, torch.Tensor):
        raise ValueError("constraint must be a tensor [N, K].")
    if constraint.dim() == 1:
        constraint = constraint[:, None]
    if constraint.dim() != 2 or constraint.shape[0] != n:
        raise ValueError(f"constraint must have shape [N, K] with N = {n}; got {tuple(constraint.shape)}.")
    if not value.is_floating_point():
        value = value.to(torch.get_default_dtype())
    constraint = constraint.to(value.dtype)
    alpha = _as_thresholds(thresholds, constraint.shape[1], constraint)
    if isinstance(num_elites, bool) or not isinstance(num_elites, int) or not 1 <= num_elites <= n:
        raise ValueError(f"num_elites must be an int in [1, N] = [1, {n}]; got {num_elites!r}.")
    if infeasible_rank not in ("objective", "violation"):
        raise ValueError(f"infeasible_rank must be 'objective' or 'violation'; got {infeasible_rank!r}.")
    if torch.isnan(value).any() or torch.isnan(constraint).any():
        raise ValueError("value / constraint contain NaN; the evaluator must return finite-or-inf numbers.")

    feasible = (constraint < alpha).all(-1) if strict else (constraint <= alpha).all(-1)
    violation = constraint_violation(constraint, alpha, violation_scale)

    # Least significant key first; every later stable sort keeps the earlier order on ties.
    # 1) objective, best first (stable: lower index first among equal values).
    order = torch.sort(value, descending=maximize, stable=True).indices
    if infeasible_rank == "violation":
        # 2) least violation first; feasible samples all have 0 and keep their objective order.
        order = order[torch.sort(violation[order], stable=True).indices]
    # 3) feasible before infeasible.
    infeasible_key = (~feasible[order]).to(torch.int8)
    order = order[torch.sort(infeasible_key, stable=True).indices]
    return EliteSelection(order[:num_elites], feasible, feasible.sum(), violation)


def elite_weights(
    value_elites: torch.Tensor,
    scheme: WeightScheme = "uniform",
    *,
    maximize: bool = True,
) -> torch.Tensor:
    """Normalised weights of the elites for the distribution update.

    Schemes (``s = V`` when maximising, ``s = -V`` otherwise):

    - ``"uniform"``: ``1 / E`` (classic CEM).
    - ``"value"``: ``s - min(s) + eps`` with ``eps = 1e-6 * (max(s) - min(s))`` (floored at
      ``1e-12``), i.e. the paper's V-weighting shifted to be positive; the worst elite keeps
      a small positive weight and all-equal values give uniform weights.
    - ``"rank"``: CMA-ES log-rank weights ``log(E + 1/2) - log(r)`` for rank ``r = 1..E``
      (best is 1), invariant to any monotone transform of ``V``; equal values are ranked
      by position (stable sort, lower index first).

    Args:
        value_elites: ``[E]`` objective values of the elites, any order.
        scheme: ``"uniform"``, ``"value"`` or ``"rank"``.

    Keyword Args:
        maximize: whether a larger objective is better.

    Returns:
        ``[E]`` non-negative weights summing to 1, aligned with ``value_elites``.

    Examples:
        >>> [round(w, 3) for w in elite_weights(torch.tensor([3.0, 1.0, 2.0]), "value").tolist()]
        [0.667, 0.0, 0.333]
        >>> elite_weights(torch.tensor([3.0, 1.0, 2.0]), "rank", maximize=False).argmax().item()
        1
    """
    if not isinstance(value_elites, torch.Tensor) or value_elites.dim() != 1 or value_elites.numel() == 0:
        raise ValueError("value_elites must be a non-empty 1-D tensor [E].")
    if torch.isnan(value_elites).any():
        raise ValueError("value_elites contain NaN.")
    v = value_elites if value_elites.is_floating_point() else value_elites.to(torch.get_default_dtype())
    e = v.shape[0]
    if scheme == "uniform":
        w = torch.ones_like(v)
    elif scheme == "value":
        s = v if maximize else -v
        if not torch.isfinite(s).all():
            raise ValueError("scheme='value' needs finite elite values.")
        w = s - s.min()
        w = w + (1e-6 * w.max()).clamp_min(1e-12)
    elif scheme == "rank":
        order = torch.sort(v, descending=maximize, stable=True).indices
        ranks = torch.empty_like(order)
        ranks[order] = torch.arange(1, e + 1, device=v.device)
        w = math.log(e + 0.5) - torch.log(ranks.to(v.dtype))
    else:
        raise ValueError(f"scheme must be 'uniform', 'value' or 'rank'; got {scheme!r}.")
    return w / w.sum()
