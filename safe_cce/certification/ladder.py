"""The certificate ladder: a finished search continued at narrower predicted widths, each a bolder rung.

The search tests its candidates' bound widened by ``1.5 sqrt(T_search / T_holdout)``
(:func:`~safe_cce.certification.search_bound`) so that its policy passes the held-out test with room to
spare; what that room costs is value (on the chain walk each 0.01 of G is worth 0.3 points of V*). The
ladder continues the search from where it ended, ``iterations`` more at each narrower width in turn,
and keeps each end as a rung. A rung's width is not floored at the search part's own bound (the
search's is): width 0 searches on the search part's estimate itself, and only the held-out test says
how bold a policy the data allow. Between consecutive rungs (and from the search's end to the first)
:func:`ladder_path` adds ``steps`` policies on the straight line between their parameters, so that the
path from the cautious search to the boldest rung is dense. The held-out test then tries the path in its
fixed order, each policy at the whole level, only once every candidate is certified, stopping at the
first that fails (``certify_tables(rungs=...)``: a fixed-sequence test, valid whichever is returned, for
the order is fixed before the held-out data are read). The path costs search time and nothing in the
level: the candidates are tested exactly as without it, and the certified policy ends near the boldest
the held-out bound allows, whatever the split.

Measured on the chain walk (seeds 0-4, the recipe's data, exact evaluation) in the closing notes and
README ("Safe means certified").
"""
from __future__ import annotations

import copy
import math
import time
from numbers import Real
from pathlib import Path
from typing import Callable, Sequence

import torch

from safe_cce.trainers.checkpoint import load_checkpoint
from safe_cce.trainers.runloop import restore_trainer, run_checkpointed

__all__ = ["climb_ladder", "rung_iterations", "ladder_error", "check_ladder", "rung_label", "ladder_path",
           "ladder_steps_error", "check_ladder_steps"]


def rung_label(width: float) -> str:
    """A rung's name in a certificate (ten digits: two widths a rule allows never share one).

    Examples:
        >>> rung_label(1.25), rung_label(1.0), rung_label(1.0000001)
        ('search at width 1.25', 'search at width 1', 'search at width 1.0000001')
    """
    return f"search at width {float(width):.10g}"


def ladder_error(widths, one_value: bool = False) -> str | None:
    """What is wrong with a ladder's widths, or None: finite numbers >= 0 (factors of the certificate's
    width; the search's own is 1.5, 0 the search part's estimate itself), each below the one before.
    ``one_value``: a command line checks its values one at a time, so a single number passes there; a
    config's ladder must be a list.

    Examples:
        >>> ladder_error([1.0, 0.5]) is None, ladder_error([1.0, 1.25]) is not None, ladder_error(1.0) is not None
        (True, True, True)
        >>> ladder_error([1.0, -0.5]) is not None
        True
    """
    if not isinstance(widths, (list, tuple)) and not one_value:
        return f"must be a list of widths (e.g. [1.0, 0.5]; [] for none), got {widths!r}"
    vals = list(widths) if isinstance(widths, (list, tuple)) else [widths]
    if not all(isinstance(x, Real) and not isinstance(x, bool) and math.isfinite(float(x)) and float(x) >= 0.0
               for x in vals):
        return (f"must be widths >= 0 (factors of the certificate's width; the search's own is 1.5, 0 its estimate "
                f"itself), got {widths!r}")
    if any(float(b) >= float(a) for a, b in zip(vals, vals[1:])):
        return f"must narrow rung by rung (each width below the one before, e.g. 1.0 0.5), got {widths!r}"
    if len({rung_label(x) for x in vals}) < len(vals):
        return f"must differ in their first ten digits (each rung is named by its width), got {widths!r}"
    return None


def check_ladder(widths) -> list[float]:
    """``widths`` as a list of floats, or a ``ValueError`` saying what is wrong (:func:`ladder_error`)."""
    error = ladder_error(widths)
    if error:
        raise ValueError(f"ladder {error}.")
    return [float(w) for w in widths]


def ladder_steps_error(steps) -> str | None:
    """What is wrong with ``ladder_steps`` (the policies :func:`ladder_path` puts between two rungs), or None.

    Examples:
        >>> ladder_steps_error(7) is None, ladder_steps_error(-1) is not None, ladder_steps_error(True) is not None
        (True, True, True)
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        return f"must be an integer >= 0 (policies between two rungs; 0 for none), got {steps!r}"
    return None


def check_ladder_steps(steps) -> int:
    """``steps`` as an int, or a ``ValueError`` saying what is wrong (:func:`ladder_steps_error`)."""
    error = ladder_steps_error(steps)
    if error:
        raise ValueError(f"ladder_steps {error}.")
    return steps


def ladder_path(start: torch.Tensor, thetas: Sequence[torch.Tensor], widths: Sequence[float], steps: int,
                start_label: str = "search", start_width: float = 1.5) -> list[tuple[str, torch.Tensor, float]]:
    """The policies the held-out test walks, in order: for each rung, ``steps`` points on the straight line
    from the previous one's parameters (the search's end ``start`` before the first rung), then the rung.

    A point ``j / (steps + 1)`` of the way holds the parameters ``(1 - t) theta_a + t theta_b``: a policy of
    the searched family (an anchored family keeps its anchors), between two ends whose predicted held-out
    bounds bracket it, so a dense path costs one more batched evaluation and no search.

    Args:
        start: ``[d]`` the search's end.
        thetas: each rung's ``[d]`` parameters (:func:`climb_ladder`), in order.
        widths: their widths.
        steps: points between two consecutive ends (0: the rungs alone).
        start_label, start_width: the search's name and width (the width only labels and scales reports).

    Returns:
        ``[(label, theta, width)]``: each point's name in the certificate, parameters and nominal width
        (a point's, the straight line's between its ends' widths).

    Examples:
        >>> path = ladder_path(torch.zeros(1), [torch.ones(1)], [1.0], 1)
        >>> [(label, float(theta[0]), width) for label, theta, width in path]
        [('1/2 of the way from search to search at width 1', 0.5, 1.25), ('search at width 1', 1.0, 1.0)]
    """
    path, prev_label, prev_theta, prev_width = [], start_label, start, float(start_width)
    for theta, width in zip(thetas, widths):
        label = rung_label(width)
        for j in range(1, int(steps) + 1):
            t = j / (int(steps) + 1)
            path.append((f"{j}/{int(steps) + 1} of the way from {prev_label} to {label}",
                         torch.lerp(prev_theta, theta, t), prev_width + t * (float(width) - prev_width)))
        path.append((label, theta, float(width)))
        prev_label, prev_theta, prev_width = label, theta, float(width)
    return path


def rung_iterations(iterations: int, ladder_iterations: int | None) -> int:
    """How many iterations the search continues at each width: ``ladder_iterations``, or by default a
    fifth of the search's own (at least 1).

    Examples:
        >>> rung_iterations(150, None), rung_iterations(150, 10), rung_iterations(3, None)
        (30, 10, 1)
    """
    return max(1, int(iterations) // 5) if ladder_iterations is None else int(ladder_iterations)


def climb_ladder(trainer, climber, widths: Sequence[float], iterations: int, scale_of: Callable[[float], float],
                 folder: str | Path | None = None, *, config: dict | None = None,
                 make_row: Callable[[object], dict] | None = None, resume: bool = False, progress: bool = False,
                 desc: str = "ladder", extra: dict | None = None) -> tuple[list[torch.Tensor], float]:
    """Continue ``trainer``'s finished search at each width of ``widths``, checkpointed in ``folder``.

    ``climber`` is a second trainer built like ``trainer`` (same population and settings) over its own
    copy of the search's evaluator, whose ``bound_scale`` is set to ``scale_of(width)`` for each rung;
    it starts from ``trainer``'s state (left untouched) and runs ``iterations`` per rung, writing
    ``folder/metrics.csv`` and a checkpoint after every iteration, so a stopped run resumes mid-rung
    (``resume``). A checkpoint that continued another end of the search (``iterations`` grew on a
    resume) is discarded.

    Args:
        trainer: the finished search (a :class:`~safe_cce.cem.ConstrainedCEM`).
        climber: the trainer that continues it.
        widths: the rungs' widths, in the order they will be tested (each narrower than the last).
        iterations: per rung (:func:`rung_iterations`).
        scale_of: width -> the evaluator's ``bound_scale``.
        folder: where the ladder's metrics and checkpoint go; None: in memory, no checkpoint.

    Keyword Args:
        config: stored with the checkpoint (with ``folder``).
        make_row: metrics -> a metrics row (the climber's mean is the current policy; with ``folder``).
        resume, progress, desc: as :func:`~safe_cce.trainers.runloop.run_checkpointed`.
        extra: further checkpoint entries (the dataset's hash).

    Returns:
        ``(thetas, seconds)``: each rung's parameters ``[d]`` in order, and the seconds spent.
    """
    start = int(trainer.iteration)
    climber.load_state_dict(copy.deepcopy(trainer.state_dict()))  # a copy: the search's own end stays a candidate
    if folder is None:
        began, thetas = time.perf_counter(), []
        for width in widths:
            climber.evaluator.bound_scale = float(scale_of(width))
            climber.run(iterations)
            thetas.append(climber.mean.detach().clone())
        return thetas, time.perf_counter() - began
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ckpt = folder / "checkpoint.pt"
    rows, spent, thetas = [], 0.0, []
    if resume and ckpt.is_file():
        state = load_checkpoint(ckpt)
        if state.get("start_iteration") == start:
            restore_trainer(climber, state, ckpt)
            rows, spent, thetas = state["rows"], state["elapsed"], [t.clone() for t in state.get("rungs", [])]
    for k, width in enumerate(widths):
        if k < len(thetas):
            continue
        climber.evaluator.bound_scale = float(scale_of(width))
        spent = run_checkpointed(climber, start + (k + 1) * iterations, ckpt, config=config or {}, make_row=make_row,
                                 rows=rows, elapsed=spent, metrics_csv=folder / "metrics.csv", progress=progress,
                                 desc=f"{desc} (width {width:g})", postfix=("exact_value", "exact_constraint_0"),
                                 algorithm="cce",
                                 extra={**(extra or {}), "start_iteration": start, "rungs": list(thetas)})
        thetas.append(climber.mean.detach().clone())
    return thetas, spent
