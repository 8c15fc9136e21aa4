"""A trust region around the behaviour for an off-policy evaluator (used by the vehicle's CEM)."""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDict

from safe_cce.prediction.evaluators import OffPolicyEvaluator

__all__ = ["ReliableEvaluator"]


class ReliableEvaluator:
    """Batched OPE in chunks of samples, with unreliable estimates replaced by pessimistic bounds.

    Off-policy estimates of policies far from the behaviour are not just noisy but biased
    (the data do not visit the states those policies reach): on the vehicle, ETD puts the
    uniform policy at V = -3.5 and G = 0 where Monte Carlo gives -12.7 and 1.57, and a random
    network at V = +1.2 although every reward is <= 0. CEM would chase such errors, so a
    sample is *rejected* when

    - its importance-weight effective sample size (``"ess"``, a fraction of T) is below
      ``min_ess`` (a trust region around the behaviour policy), or
    - an estimate lies outside the range that any policy can attain: ``V > value_max + tol``
      or ``G_k < constraint_min - tol`` (on the vehicle every reward is <= 0 and every cost
      >= 0, so ``value_max = 0`` and ``constraint_min = 0``; ``tol`` absorbs the estimation
      noise of policies that really sit at the bound). Such estimates mean the emphatic LSTD
      system is ill-conditioned for that policy, which happens as CEM pushes the ESS down.

    A rejected sample gets the constraint ``constraint_ceiling`` (it is infeasible) and the
    objective ``value_floor * (1 + max(0, min_ess - ess) / min_ess)`` (``value_floor < 0``): it
    ranks below every accepted sample, and among rejected samples those nearer the trust
    region rank first, so a generation that is rejected entirely still moves back toward it. The raw estimates stay in ``"raw_value"`` / ``"raw_constraint"`` (and
    ``"raw_constraint_<k>"`` ``[N]``), the flag in ``"rejected"``.

    Args:
        evaluator: an :class:`~safe_cce.prediction.evaluators.OffPolicyEvaluator`.
        min_ess: ESS fraction below which an estimate is rejected (0 disables).
        value_max, constraint_min: the attainable bounds (None disables each check).
        tol: slack of the bound checks.
        value_floor: objective given to rejected samples.
        constraint_ceiling: ``[K]`` constraint given to rejected samples.
        chunk: samples per evaluator call (bounds the ``[N, T, A]`` ratio tensor).
    """

    def __init__(self, evaluator: OffPolicyEvaluator, *, min_ess: float = 0.4, value_max: float | None = 0.0,
                 constraint_min: float | None = 0.0, tol: float = 0.05, value_floor: float = -100.0,
                 constraint_ceiling: float | Sequence[float] = 8.0, chunk: int = 16) -> None:
        if not value_floor < 0:
            raise ValueError(f"value_floor must be < 0, got {value_floor}.")
        self.evaluator, self.min_ess, self.chunk = evaluator, float(min_ess), int(chunk)
        self.value_max, self.constraint_min, self.tol = value_max, constraint_min, float(tol)
        self.value_floor = float(value_floor)
        self.constraint_ceiling = torch.as_tensor(constraint_ceiling, dtype=torch.float64).reshape(-1)

    def __call__(self, theta: torch.Tensor) -> TensorDict:
        outs = [self.evaluator(t).exclude("weights") for t in theta.split(self.chunk)]
        out = torch.cat(outs)
        value, constraint = out.get("value"), out.get("constraint")
        bad = out.get("ess") < self.min_ess
        if self.value_max is not None:
            bad |= value > self.value_max + self.tol
        if self.constraint_min is not None:
            bad |= (constraint < self.constraint_min - self.tol).any(-1)
        bad |= ~(torch.isfinite(value) & torch.isfinite(constraint).all(-1))
        out.set("raw_value", value.clone())
        out.set("raw_constraint", constraint.clone())
        for k in range(constraint.shape[1]):  # [N] entries, so that the trainer logs their means
            out.set(f"raw_constraint_{k}", constraint[:, k].clone())
        ess = out.get("ess").to(value)
        shortfall = ((self.min_ess - ess).clamp_min(0.0) / self.min_ess) if self.min_ess > 0 else torch.zeros_like(ess)
        out.set("value", torch.where(bad, self.value_floor * (1.0 + shortfall), value))
        ceiling = self.constraint_ceiling.to(constraint).expand_as(constraint)
        out.set("constraint", torch.where(bad[:, None], ceiling, constraint))
        out.set("rejected", bad.to(value.dtype))
        return out

