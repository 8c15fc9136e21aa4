"""The sweep's methods: each name maps to one existing pipeline and its config class.

- ``cce-<evaluator>``, one per name in :data:`safe_cce.experiment.EVALUATORS`:
  :func:`~safe_cce.experiment.run_finite_cce` with ``FiniteCCEConfig(evaluator=<evaluator>)``;
- ``cac``: the constrained actor-critic pipeline ``run_finite_cac`` with ``FiniteCACConfig``;
- ``empirical-lp``: ``safe_cce.experiment.run_empirical_lp`` (the LP on the model estimated from
  the behaviour data) with ``FiniteCCEConfig``.

Settings resolve as in the figure recipes: the config class's defaults < the benchmark recipe's
``DEFAULTS`` (its ``alpha``/``gamma`` always, its training settings for the FiniteCCEConfig
methods; for ETD/PTD its ``TD_SETTINGS``/``TD_MARGIN``, without a confidence bound) < the
sweep's overrides < the trial's threshold and seed.
"""
from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable

__all__ = ["method_names", "config_class", "runner", "build_config", "recipe_settings", "check_available",
           "MethodUnavailable"]

CAC = "cac"
EMPIRICAL_LP = "empirical-lp"


class MethodUnavailable(ValueError):
    """A method this version of safe_cce does not provide."""


def _cac_api() -> tuple[type, Callable]:
    """(FiniteCACConfig, run_finite_cac): the one place that says where CAC's pipeline lives."""
    from safe_cce.cli import FiniteCACConfig, run_finite_cac

    return FiniteCACConfig, run_finite_cac


def _empirical_lp() -> Callable:
    try:
        from safe_cce.experiment import run_empirical_lp
    except ImportError:
        raise MethodUnavailable(
            "method 'empirical-lp' is not available in this version of safe_cce "
            "(safe_cce.experiment.run_empirical_lp is missing); drop it from the methods.") from None
    return run_empirical_lp


def method_names() -> tuple[str, ...]:
    """Every method name, the CCE ones derived from ``safe_cce.experiment.EVALUATORS``.

    Examples:
        >>> names = method_names()
        >>> "cce-etd-lstd" in names and "cac" in names and names[-1] == "empirical-lp"
        True
    """
    from safe_cce.experiment import EVALUATORS

    return (*(f"cce-{e}" for e in EVALUATORS), CAC, EMPIRICAL_LP)


def _check_name(method: str) -> None:
    names = method_names()
    if method not in names:
        raise ValueError(f"unknown method {method!r}; choose from {list(names)}.")


def check_available(method: str) -> None:
    """Raise a one-line error for an unknown method or one this version lacks."""
    _check_name(method)
    if method == EMPIRICAL_LP:
        _empirical_lp()


def config_class(method: str) -> type:
    """The config dataclass of ``method``'s pipeline."""
    _check_name(method)
    if method == CAC:
        return _cac_api()[0]
    from safe_cce.experiment import FiniteCCEConfig

    return FiniteCCEConfig


def config_fields(method: str) -> set[str]:
    return {f.name for f in dataclasses.fields(config_class(method))}


def runner(method: str) -> Callable[[Any, Any], dict]:
    """``run(config, out) -> summary`` of ``method`` (resuming from ``out``'s checkpoint if any)."""
    _check_name(method)
    if method == CAC:
        run = _cac_api()[1]
    elif method == EMPIRICAL_LP:
        run = _empirical_lp()
    else:
        from safe_cce.experiment import run_finite_cce as run
    return lambda config, out: run(config, out, resume=True, progress=False)


def _recipe(benchmark: str):
    try:
        return importlib.import_module(f"recipes.{benchmark}")
    except ImportError:
        return None


def recipe_settings(benchmark: str, evaluator: str | None = None) -> dict:
    """The figure recipe's settings (recipes/<benchmark>.py) for a run with ``evaluator``.

    Its ``DEFAULTS``; for an evaluator without a standard error, also its ``TD_SETTINGS`` and
    ``TD_MARGIN`` (the ETD/PTD runs of the figures) and no confidence bound (the bound needs the
    tabular evaluator's standard error).
    """
    from safe_cce.experiment import TABULAR
    from safe_cce.prediction.evaluators import METHODS

    module = _recipe(benchmark)
    values = dict(getattr(module, "DEFAULTS", {}))
    if evaluator is not None and TABULAR.get(evaluator) != "certainty-equivalence":
        if evaluator in METHODS:
            values.update(getattr(module, "TD_SETTINGS", {}))
            if hasattr(module, "TD_MARGIN"):
                values["margin"] = module.TD_MARGIN
        values["confidence"] = None
    return values


def build_config(method: str, benchmark: str, *, seed: int, threshold: list[float] | None = None,
                 overrides: dict | None = None, env_kwargs: dict | None = None) -> Any:
    """The config of one trial: the class's defaults < the recipe's settings < ``overrides`` < the trial's.

    Args:
        method: a name of :func:`method_names`.
        benchmark: a finite benchmark name.
        seed: the config's seed (data collection and the trainer).
        threshold: the constraint thresholds alpha (None: the recipe's or the benchmark's).
        overrides: config fields; those ``method``'s config lacks are ignored (the caller checks
            that each belongs to some method).
        env_kwargs: benchmark constructor arguments (over the recipe's alpha/gamma).

    Returns:
        the config dataclass instance.
    """
    cls = config_class(method)
    fields = config_fields(method)
    evaluator = method[len("cce-"):] if method.startswith("cce-") else None
    recipe = recipe_settings(benchmark, evaluator)
    env = {k: recipe.pop(k) for k in ("alpha", "gamma") if k in recipe}
    values = cls().to_dict()
    if cls is not _cac_api()[0]:  # the recipes' training settings are FiniteCCEConfig's
        values.update({k: v for k, v in recipe.items() if k in fields})
    values.update({k: v for k, v in (overrides or {}).items() if k in fields})
    env.update(values.get("env_kwargs") or {})
    env.update(env_kwargs or {})
    if threshold is not None:
        env["alpha"] = list(threshold)
    values.update(benchmark=benchmark, env_kwargs=env, seed=seed)
    if evaluator is not None:
        values["evaluator"] = evaluator
    return cls(**values)
