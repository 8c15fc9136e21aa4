"""The sweep's methods: each name maps to one existing pipeline and its config class.

- ``cce-<evaluator>``, one per name in :data:`safe_cce.pipelines.config.EVALUATORS`:
  :func:`~safe_cce.pipelines.finite_cce.run_finite_cce` with ``FiniteCCEConfig(evaluator=<evaluator>)``;
- ``cac``: the constrained actor-critic pipeline ``run_finite_cac`` with ``FiniteCACConfig``;
- ``empirical-lp``: ``safe_cce.pipelines.empirical_lp.run_empirical_lp`` (the LP on the model estimated from
  the behaviour data) with ``FiniteCCEConfig``.

Settings resolve as in ``safe-cce train`` and the figure recipes: the config class's defaults <
the benchmark's preset (``safe_cce.pipelines.presets``; for ETD/PTD its ``TD_PRESETS`` entry, without a
confidence bound) < the sweep's overrides < the trial's threshold and
seed; alpha and gamma are the benchmark's own unless set.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

__all__ = ["method_names", "config_class", "runner", "build_config", "recipe_settings", "check_available",
           "MethodUnavailable"]

CAC = "cac"
EMPIRICAL_LP = "empirical-lp"


class MethodUnavailable(ValueError):
    """A method this version of safe_cce does not provide."""


def _cac_api() -> tuple[type, Callable]:
    """(FiniteCACConfig, run_finite_cac): the one place that says where CAC's pipeline lives."""
    from safe_cce.pipelines.finite_cac import FiniteCACConfig, run_finite_cac

    return FiniteCACConfig, run_finite_cac


def _empirical_lp() -> Callable:
    try:
        from safe_cce.pipelines.empirical_lp import run_empirical_lp
    except ImportError:
        raise MethodUnavailable(
            "method 'empirical-lp' is not available in this version of safe_cce "
            "(safe_cce.pipelines.empirical_lp.run_empirical_lp is missing); drop it from the methods.") from None
    return run_empirical_lp


def method_names() -> tuple[str, ...]:
    """Every method name, the CCE ones derived from ``safe_cce.pipelines.config.EVALUATORS``.

    Examples:
        >>> names = method_names()
        >>> "cce-etd-lstd" in names and "cac" in names and names[-1] == "empirical-lp"
        True
    """
    from safe_cce.pipelines.config import EVALUATORS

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
    from safe_cce.pipelines.config import FiniteCCEConfig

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
        from safe_cce.pipelines.finite_cce import run_finite_cce as run
    return lambda config, out: run(config, out, resume=True, progress=False)


def recipe_settings(benchmark: str, evaluator: str | None = None) -> dict:
    """The figures' CCE settings of ``benchmark`` for a run with ``evaluator``.

    The benchmark's preset (:func:`safe_cce.pipelines.presets.cce_preset`, as ``safe-cce train`` uses); for
    ETD/PTD also :func:`~safe_cce.pipelines.presets.td_preset` (the figures' ETD/PTD runs, with their
    margin); and no confidence bound for an evaluator without a standard error.
    """
    from safe_cce.pipelines.config import has_standard_error
    from safe_cce.utils.registry import OFF_POLICY_METHODS
    from safe_cce.pipelines.presets import cce_preset, td_preset

    values = cce_preset(benchmark)
    if evaluator is not None and not has_standard_error(evaluator):
        if evaluator in OFF_POLICY_METHODS:
            values.update(td_preset(benchmark))
        values["confidence"] = None
    return values


def default_alpha(benchmark: str) -> list | None:
    """The benchmark's own thresholds (its constructor's ``alpha`` default) as a list."""
    import inspect

    import safe_cce_envs as envs

    param = inspect.signature(envs.BENCHMARKS[benchmark].__init__).parameters.get("alpha")
    if param is None or param.default is inspect.Parameter.empty:
        return None
    return [float(a) for a in (param.default if isinstance(param.default, (list, tuple)) else [param.default])]


def build_config(method: str, benchmark: str, *, seed: int, threshold: list[float] | None = None,
                 overrides: dict | None = None, env_kwargs: dict | None = None) -> Any:
    """The config of one trial: the class's defaults < :func:`recipe_settings` < ``overrides`` < the trial's.

    Args:
        method: a name of :func:`method_names`.
        benchmark: a finite benchmark name.
        seed: the config's seed (data collection and the trainer).
        threshold: the constraint thresholds alpha (None: the benchmark's own).
        overrides: config fields; those ``method``'s config lacks are ignored (the caller checks
            that each belongs to some method).
        env_kwargs: benchmark constructor arguments.

    Returns:
        the config dataclass instance.
    """
    cls = config_class(method)
    fields = config_fields(method)
    evaluator = method[len("cce-"):] if method.startswith("cce-") else None
    values = cls().to_dict()
    if cls is not _cac_api()[0]:  # the presets are FiniteCCEConfig settings
        values.update({k: v for k, v in recipe_settings(benchmark, evaluator).items() if k in fields})
    values.update({k: v for k, v in (overrides or {}).items() if k in fields})
    env = {**(values.get("env_kwargs") or {}), **(env_kwargs or {})}
    if threshold is not None:
        env["alpha"] = list(threshold)
    elif "alpha" not in env and default_alpha(benchmark) is not None:
        env["alpha"] = default_alpha(benchmark)  # explicit, so that the trial's folder and labels name it
    values.update(benchmark=benchmark, env_kwargs=env, seed=seed)
    if evaluator is not None:
        values["evaluator"] = evaluator
    return cls(**values)
