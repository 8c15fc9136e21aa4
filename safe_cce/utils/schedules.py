"""Schedules: callables ``j -> value`` of a 0-based step index, for every trainer and estimator.

- :class:`Constant`, :class:`Linear`, :class:`Geometric`: the CEM quantile ``rho_j`` and sample
  count ``n_j`` over iterations (:class:`~safe_cce.cem.ConstrainedCEM`).
- :class:`PowerSchedule`: the decaying step size ``scale * (offset / (offset + n)) ** exponent``
  of the stochastic-approximation methods: the actor-critic's three timescales
  (:class:`~safe_cce.cac.ConstrainedActorCritic`) and the incremental ETD / PTD step
  (:func:`decaying_step_size`).

All are small frozen dataclasses (not lambdas), so configs can be logged, pickled and saved.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Real
from typing import Callable, Union

__all__ = [
    "Schedule",
    "ScheduleLike",
    "Constant",
    "Linear",
    "Geometric",
    "PowerSchedule",
    "constant",
    "linear",
    "geometric",
    "decaying_step_size",
    "as_schedule",
    "as_step_size",
    "check_elite_fraction",
    "check_num_samples",
    "MIN_SAMPLES",
]

Schedule = Callable[[int], float]
ScheduleLike = Union[float, int, Schedule]


def _check_steps(steps: int) -> None:
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int; got {steps!r}.")


@dataclass(frozen=True)
class Constant:
    """``x_j = value`` for every ``j``."""

    value: float

    def __call__(self, j: int) -> float:
        return self.value


@dataclass(frozen=True)
class Linear:
    """``x_j`` goes linearly from ``start`` (``j = 0``) to ``end`` (``j >= steps``), then stays."""

    start: float
    end: float
    steps: int

    def __post_init__(self) -> None:
        _check_steps(self.steps)

    def __call__(self, j: int) -> float:
        t = min(max(j, 0), self.steps) / self.steps
        return self.start + (self.end - self.start) * t


@dataclass(frozen=True)
class Geometric:
    """``x_j = start * (end / start) ** (min(j, steps) / steps)``: a constant ratio per step."""

    start: float
    end: float
    steps: int

    def __post_init__(self) -> None:
        _check_steps(self.steps)
        if not (self.start > 0 and self.end > 0):
            raise ValueError(f"geometric schedule needs start, end > 0; got {self.start}, {self.end}.")

    def __call__(self, j: int) -> float:
        t = min(max(j, 0), self.steps) / self.steps
        return self.start * math.exp(t * math.log(self.end / self.start))


@dataclass(frozen=True)
class PowerSchedule:
    """Step size ``scale * (offset / (offset + n)) ** exponent``, i.e. ``~ n^-exponent``.

    ``offset = 1`` gives ``scale / (n + 1) ** exponent``; a larger offset keeps the step near
    ``scale`` for the first ``~offset`` updates before the power-law decay sets in. The
    Robbins-Monro conditions (``sum = inf``, ``sum of squares < inf``) hold for
    ``0.5 < exponent <= 1``; ``exponent = 0`` is a constant step.

    Examples:
        >>> PowerSchedule(1.0, 1.0)(3)
        0.25
    """

    scale: float
    exponent: float
    offset: float = 1.0

    def __post_init__(self) -> None:
        for name in ("scale", "exponent", "offset"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, Real) or not math.isfinite(v):
                raise ValueError(f"PowerSchedule {name} must be a finite number; got {v!r}.")
        if not (self.scale > 0 and self.exponent >= 0 and self.offset > 0):
            raise ValueError(f"PowerSchedule needs scale > 0, exponent >= 0, offset > 0; got {self}.")

    def __call__(self, n: int) -> float:
        return self.scale * (self.offset / (self.offset + n)) ** self.exponent


def constant(value: float) -> Constant:
    """A schedule that always returns ``value``.

    Examples:
        >>> constant(0.1)(7)
        0.1
    """
    return Constant(value)


def linear(start: float, end: float, steps: int) -> Linear:
    """Linear interpolation from ``start`` to ``end`` over ``steps`` iterations, then constant.

    Examples:
        >>> s = linear(0.5, 0.1, 4)
        >>> [round(s(j), 2) for j in range(6)]
        [0.5, 0.4, 0.3, 0.2, 0.1, 0.1]
    """
    return Linear(start, end, steps)


def geometric(start: float, end: float, steps: int) -> Geometric:
    """Geometric interpolation (constant ratio) from ``start`` to ``end`` over ``steps``.

    Examples:
        >>> s = geometric(100, 400, 2)
        >>> [round(s(j)) for j in range(4)]
        [100, 200, 400, 400]
    """
    return Geometric(start, end, steps)


def as_schedule(x: ScheduleLike) -> Schedule:
    """Coerce a number to :func:`constant`; return callables unchanged.

    Examples:
        >>> as_schedule(50)(3), as_schedule(linear(0, 1, 2))(1)
        (50, 0.5)
    """
    if isinstance(x, bool):
        raise TypeError("a schedule cannot be a bool.")
    if isinstance(x, Real):
        return Constant(x)
    if callable(x):
        return x
    raise TypeError(f"expected a number or a callable j -> value; got {type(x).__name__}.")


def decaying_step_size(a0: float, power: float = 0.75, offset: float = 100.0) -> PowerSchedule:
    """The incremental ETD / PTD step size ``t -> a0 * (offset / (offset + t)) ** power``.

    Args:
        a0: the first step size (``t = 0``).
        power: decay exponent (``(0.5, 1]`` for Robbins-Monro convergence; 0 = constant).
        offset: the number of steps over which the step size roughly halves the first time
            (for ``power = 1``).

    Returns:
        A :class:`PowerSchedule`, usable as ``step_size=`` of the incremental methods.

    Examples:
        >>> sched = decaying_step_size(0.1, power=1.0, offset=10.0)
        >>> sched(0), sched(10)
        (0.1, 0.05)
    """
    return PowerSchedule(float(a0), float(power), float(offset))


def as_step_size(x: float | Schedule, name: str = "step size") -> Schedule:
    """A positive number as a constant step; callables unchanged.

    Examples:
        >>> as_step_size(0.5)(100)
        0.5
    """
    if callable(x):
        return x
    if isinstance(x, bool) or not isinstance(x, Real) or not x > 0:
        raise ValueError(f"{name} must be a positive number or a callable n -> step; got {x!r}.")
    return Constant(float(x))


def check_elite_fraction(rho: float, j: int) -> float:
    """Validate ``rho_j`` in ``(0, 1]`` and return it as a float."""
    if isinstance(rho, bool) or not isinstance(rho, Real) or not 0.0 < float(rho) <= 1.0:
        raise ValueError(f"elite_fraction (rho_j) must lie in (0, 1]; the schedule gave {rho!r} at j = {j}.")
    return float(rho)


# Algorithm 1 of the paper draws n_j > 10 samples per iteration: the one rule for every caller (the CEM
# trainer here, and the range check of every `samples` setting in safe_cce.pipelines.checks)
MIN_SAMPLES = 11


def check_num_samples(n: float, j: int) -> int:
    """Validate ``n_j`` (rounded to the nearest int) is ``> 10`` (:data:`MIN_SAMPLES`), as Algorithm 1 requires."""
    if isinstance(n, bool) or not isinstance(n, Real) or not math.isfinite(float(n)):
        raise ValueError(f"num_samples (n_j) must be a number; the schedule gave {n!r} at j = {j}.")
    n_int = int(round(float(n)))
    if n_int < MIN_SAMPLES:
        raise ValueError(
            f"num_samples (n_j) must be an integer > 10 (Algorithm 1 of the paper); "
            f"the schedule gave {n!r} at j = {j}."
        )
    return n_int
