"""An attribute of an env (or any object) that may not have it, read without surprises.

TorchRL's batched envs (``SerialEnv``, ``ParallelEnv``) forward unknown attributes to their
workers; before the first reset and after ``close()`` (a ``Collector`` closes the env it drove
on ``shutdown()``) they have none: a ``SerialEnv``'s lookup recurses until Python's
``RecursionError``, a ``ParallelEnv``'s raises ``RuntimeError`` ("Trying to access attributes of
closed/non started environments"), and ``getattr(env, name, default)`` catches neither. The library reads optional env attributes
(``model``, ``config``, ``gamma``, ``thresholds``) through :func:`optional_attribute`.
"""
from __future__ import annotations

from typing import Any

__all__ = ["optional_attribute"]


def optional_attribute(obj: Any, name: str, default: Any = None) -> Any:
    """``getattr(obj, name, default)``, also when the lookup itself fails (a closed batched env).

    Examples:
        >>> optional_attribute(object(), "model") is None
        True
        >>> class Recursing:
        ...     def __getattr__(self, name):
        ...         return getattr(self, name)
        >>> optional_attribute(Recursing(), "model", 0)
        0
        >>> class NotStarted:  # a ParallelEnv before its first reset
        ...     def __getattr__(self, name):
        ...         raise RuntimeError("Trying to access attributes of closed/non started environments.")
        >>> optional_attribute(NotStarted(), "gamma", 0.9)
        0.9
    """
    try:
        return getattr(obj, name, default)
    except (AttributeError, RecursionError, RuntimeError):
        return default
