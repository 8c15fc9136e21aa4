"""Numbers as short text, for the command line's lines and the reproduction report."""
from __future__ import annotations

import math
from typing import Any

__all__ = ["fmt", "fmt_se"]


def fmt(v: Any, digits: int = 4) -> str:
    """``v`` with ``digits`` significant digits; lists bracketed, bools as yes/no, None as n/a.

    Examples:
        >>> fmt([1.23456, None, True])
        '[1.235, n/a, yes]'
    """
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return "nan" if isinstance(v, float) and math.isnan(v) else f"{v:.{digits}g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(fmt(x, digits) for x in v) + "]"
    return str(v)


def fmt_se(se: float | None, spec: str = ".4f") -> str:
    """A standard error as text: ``format(se, spec)``, or ``n/a (one run)`` for NaN (one run has none).

    Examples:
        >>> fmt_se(0.01234), fmt_se(float("nan"))
        ('0.0123', 'n/a (one run)')
    """
    if se is None:
        return "n/a"
    return "n/a (one run)" if math.isnan(float(se)) else format(float(se), spec)
