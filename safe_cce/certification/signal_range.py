"""The one-step signal range a certificate takes, and when it can take none.

Every bound of :mod:`safe_cce.prediction.functional.bounds` values what the data did not see
(unvisited pairs, unseen successors, the Hoeffding ranges) at the ends of the one-step signals'
range. That range must come from ALL the data, or from the user: the held-out part alone can miss a
rare cost (FrozenLake-v1, a cost on entering cell 3, 1,000 frames: 7 costs in the data, none held
out, and every candidate was certified at a G bound of 0 against a true G of 0.051). A cost the data
never show varying gives no range at all, so it certifies nothing unless its range is given.
"""
from __future__ import annotations

import math

import torch

__all__ = ["checked_signal_range", "flat_cost_reason", "range_from_pairs", "range_record", "range_caveat"]


def checked_signal_range(low: torch.Tensor, high: torch.Tensor, given=None) -> tuple[torch.Tensor, torch.Tensor]:
    """``([C], [C])`` the range to certify with: ``given`` (checked to hold the data's), else the data's.

    Args:
        low, high: ``[C]`` the smallest and largest one-step signal in all the data (reward, then costs).
        given: None, or ``(low, high)``, each ``[C]``: a range known beforehand (a cost indicator's 0 and 1).

    Returns:
        ``(low, high)`` float64.

    Raises:
        ValueError: ``given`` is malformed or does not hold the data's signals.

    Examples:
        >>> lo, hi = checked_signal_range(torch.tensor([1.0, 0.0]), torch.tensor([1.0, 0.0]), ([0, 0], [1, 1]))
        >>> lo.tolist(), hi.tolist()
        ([0.0, 0.0], [1.0, 1.0])
    """
    lo, hi = (torch.as_tensor(x, dtype=torch.float64).reshape(-1) for x in (low, high))
    if given is None:
        return lo, hi
    try:
        g_lo, g_hi = (torch.as_tensor(x, dtype=torch.float64).reshape(-1) for x in given)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"signal_range must be (low, high), each [{lo.numel()}] numbers (reward, then costs); got "
                         f"{given!r}.") from None
    if g_lo.shape != lo.shape or g_hi.shape != hi.shape or (g_lo > lo).any() or (g_hi < hi).any():
        raise ValueError(f"signal_range must be (low, high), each [{lo.numel()}] (reward, then costs), holding the "
                         f"data's signals: they range over [{lo.tolist()}, {hi.tolist()}]; got {given!r}.")
    return g_lo, g_hi


def flat_cost_reason(low: torch.Tensor, high: torch.Tensor) -> str | None:
    """Why a certificate with this ``[C]`` range (reward, then costs) can certify nothing, or None.

    Examples:
        >>> flat_cost_reason(torch.tensor([0.0, 0.0]), torch.tensor([1.0, 0.0]))[:40]
        'its cost(s) [0] never vary in the data ('
        >>> flat_cost_reason(torch.tensor([0.0, 0.0]), torch.tensor([1.0, 1.0])) is None
        True
    """
    lo, hi = torch.as_tensor(low).reshape(-1), torch.as_tensor(high).reshape(-1)
    flat = [k for k in range(lo.numel() - 1) if float(hi[1 + k] - lo[1 + k]) == 0.0]
    if not flat:
        return None
    return (f"its cost(s) {flat} never vary in the data (every step's cost is {float(lo[1 + flat[0]]):g}), so no "
            "bound can tell what they are where the data did not go: collect data in which the cost occurs, or "
            "pass its known range (signal_range=)")


def range_from_pairs(values, num_signals: int) -> tuple[list[float], list[float]] | None:
    """``(low, high)`` from a flat list of one ``low, high`` pair per signal (reward, then costs), or None.

    The command line's and :class:`~safe_cce.pipelines.FiniteCCEConfig`'s form (``--signal-range 0 1 0 1``:
    the reward in ``[0, 1]``, the cost in ``[0, 1]``).

    Raises:
        ValueError: not ``2 * num_signals`` finite numbers, or a low above its high.

    Examples:
        >>> range_from_pairs([0, 1, 0, 5], 2)
        ([0.0, 0.0], [1.0, 5.0])
    """
    if values is None:
        return None
    vals = [float(v) for v in values]
    if len(vals) != 2 * num_signals or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"signal_range must be {2 * num_signals} finite numbers, a low and a high for each of the "
                         f"{num_signals} signals (reward, then costs), e.g. --signal-range 0 1 0 1; got {values!r}.")
    low, high = vals[0::2], vals[1::2]
    bad = [i for i, (lo, hi) in enumerate(zip(low, high)) if lo > hi]
    if bad:
        raise ValueError(f"signal_range gives signal {bad[0]} the low {low[bad[0]]:g} above its high "
                         f"{high[bad[0]]:g}: give each signal's pair as low, high.")
    return low, high


def range_record(low: torch.Tensor, high: torch.Tensor, given: bool) -> dict:
    """A certificate's ``data["signal_range"]``: the range it bounded with and whether the user gave it.

    Examples:
        >>> range_record(torch.tensor([0.0, 0.0]), torch.tensor([1.0, 0.05]), False)["given"]
        False
    """
    return {"low": torch.as_tensor(low).tolist(), "high": torch.as_tensor(high).tolist(), "given": bool(given)}


def range_caveat(signal_range: dict | None) -> str:
    """What a claim assumes of the one-step signals' range (a certificate's ``data["signal_range"]``: ``low``,
    ``high`` and ``given``): nothing when the user gave it, else that the data's range is the true one.

    Examples:
        >>> range_caveat({"low": [0.0, 0.0], "high": [1.0, 0.05], "given": False})[:44]
        "it takes the one-step signals' range from th"
        >>> range_caveat({"low": [0.0], "high": [1.0], "given": True})
        ''
    """
    if not signal_range or signal_range.get("given"):
        return ""
    f = lambda xs: ", ".join(f"{x:.4g}" for x in xs)  # noqa: E731
    return (f"it takes the one-step signals' range from the data, [{f(signal_range['low'])}] to "
            f"[{f(signal_range['high'])}] (reward, then costs): a cost beyond it that the data never show is not "
            "covered; declare the known range (signal_range= in Python, --signal-range on the command line)")
