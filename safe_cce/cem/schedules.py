"""Iteration schedules for the CEM quantile ``rho_j`` and sample count ``n_j``.

A schedule is any callable ``j -> value`` of the 0-based iteration index ``j``. The classes
here are small picklable dataclasses (not lambdas) so configs can be logged and saved.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Real
from typing import Callable, Union

__all__ = [
    "Schedule",
    "Constant",
    "Linear",
    "Geometric",
    "constant",
    "linear",
    "geometric",
    "as_schedule",
    "check_elite_fraction",
    "check_num_samples",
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


def check_elite_fraction(rho: float, j: int) -> float:
    """Validate ``rho_j`` in ``(0, 1]`` and return it as a float."""
    if isinstance(rho, bool) or not isinstance(rho, Real) or not 0.0 < float(rho) <= 1.0:
        raise ValueError(f"elite_fraction (rho_j) must lie in (0, 1]; the schedule gave {rho!r} at j = {j}.")
    return float(rho)


def check_num_samples(n: float, j: int) -> int:
    """Validate ``n_j`` (rounded to the nearest int) is ``> 10``, as Algorithm 1 requires."""
    if isinstance(n, bool) or not isinstance(n, Real) or not math.isfinite(float(n)):
        raise ValueError(f"num_samples (n_j) must be a number; the schedule gave {n!r} at j = {j}.")
    n_int = int(round(float(n)))
    if n_int <= 10:
        raise ValueError(
            f"num_samples (n_j) must be an integer > 10 (Algorithm 1 of the paper); "
            f"the schedule gave {n!r} at j = {j}."
        )
    return n_int
