"""A sweep's grid (benchmark x method x threshold x config fields x seed) and its trials.

A spec is a small JSON object (or the equivalent flags of ``python -m safe_cce.sweep``)::

    {"benchmarks": ["threshold_mdp", "random_mdp"],
     "methods": ["cce-etd-lstd", "cac", "empirical-lp"],                       # or {benchmark: list}
     "seeds": [0, 1, 2, 3, 4],
     "thresholds": {"threshold_mdp": [0, 1, 2, 4], "random_mdp": [-1, -0.5]},   # or one list for all
     "config": {"iterations": 30, "env.num_states": 100},     # every method that has the field
     "method_config": {"cac": {"iterations": 200}},           # one method
     "grid": {"samples": [50, 100]}}                          # an extra grid axis

``env.<name>`` keys are benchmark constructor arguments. A grid axis over a field that a method's
config lacks collapses to one trial for that method.
"""
from __future__ import annotations

import itertools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from safe_cce.sweep import methods as M

__all__ = ["SweepSpec", "Trial", "expand", "load_spec"]

FINITE = ("chain_walk", "random_mdp", "threshold_mdp")
ENV_PREFIX = "env."


@dataclass
class SweepSpec:
    """What to sweep (see the module docstring).

    Args:
        benchmarks: finite benchmark names.
        methods: method names (:func:`safe_cce.sweep.methods.method_names`), or
            ``{benchmark: names}``.
        seeds: config seeds.
        thresholds: a list of thresholds for every benchmark, or ``{benchmark: list}``; a
            threshold is a number (one constraint) or a list (one per constraint); None or a
            missing benchmark: its default alpha.
        config: overrides for every method whose config has the field (``env.X``: env argument).
        method_config: ``{method: overrides}``.
        grid: ``{field: [values]}``, extra axes (``env.X`` allowed).
    """

    benchmarks: list[str]
    methods: list | dict
    seeds: list[int] = field(default_factory=lambda: [0])
    thresholds: list | dict | None = None
    config: dict = field(default_factory=dict)
    method_config: dict = field(default_factory=dict)
    grid: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class Trial:
    """One pipeline run: ``method`` on ``config`` (a dict of its config class) into ``key``/."""

    key: str
    benchmark: str
    method: str
    seed: int
    threshold: tuple | None
    extra: tuple  # ((field, value), ...) of the grid axes
    config: dict

    def labels(self) -> dict:
        """benchmark, method, threshold (the config's alpha when the grid leaves it), grid values, seed."""
        alpha = list(self.threshold) if self.threshold is not None else self.config.get("env_kwargs", {}).get("alpha")
        return {"benchmark": self.benchmark, "method": self.method,
                "threshold": alpha if alpha is None or isinstance(alpha, list) else [alpha],
                **{k: v for k, v in self.extra}, "seed": self.seed, "grid": [k for k, _ in self.extra]}


def load_spec(path: str | Path) -> SweepSpec:
    """Read a JSON spec; a one-line error for unreadable files or unknown keys."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"no sweep spec at {path}.") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"sweep spec {path} is not valid JSON ({err}).") from None
    if not isinstance(data, dict):
        raise ValueError(f"sweep spec {path} must hold a JSON object.")
    allowed = set(SweepSpec.__dataclass_fields__)
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ValueError(f"sweep spec {path} has unknown keys {unknown}; valid ones are {sorted(allowed)}.")
    for key in ("benchmarks", "methods"):
        data.setdefault(key, [])
    return SweepSpec(**data)


def _split(overrides: dict) -> tuple[dict, dict]:
    fields = {k: v for k, v in overrides.items() if not k.startswith(ENV_PREFIX)}
    env = {k[len(ENV_PREFIX):]: v for k, v in overrides.items() if k.startswith(ENV_PREFIX)}
    return fields, env


def _thresholds(spec: SweepSpec, benchmark: str) -> list[tuple | None]:
    t = spec.thresholds
    if isinstance(t, dict):
        unknown = sorted(set(t) - set(spec.benchmarks))
        if unknown:
            raise ValueError(f"thresholds given for {unknown}, which are not among the benchmarks {spec.benchmarks}.")
        t = t.get(benchmark)
    if t is None or t == []:
        return [None]
    if not isinstance(t, list):
        raise ValueError(f"thresholds must be a list (or {{benchmark: list}}), got {t!r}.")
    out = []
    for a in t:
        a = a if isinstance(a, list) else [a]
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in a):
            raise ValueError(f"a threshold must be a number or a list of numbers, got {a!r}.")
        out.append(tuple(float(x) for x in a))
    return out


def _methods(spec: SweepSpec, benchmark: str) -> list[str]:
    return spec.methods.get(benchmark, []) if isinstance(spec.methods, dict) else spec.methods


def _all_methods(spec: SweepSpec) -> list[str]:
    return list(dict.fromkeys(m for b in spec.benchmarks for m in _methods(spec, b)))


def _fmt(v: Any) -> str:
    text = "_".join(f"{x:g}" for x in v) if isinstance(v, (list, tuple)) else (
        f"{v:g}" if isinstance(v, float) else json.dumps(v) if not isinstance(v, str) else v)
    return re.sub(r"[^A-Za-z0-9.+_-]", "_", text)


def _validate(spec: SweepSpec) -> None:
    if not spec.benchmarks or not spec.methods or not spec.seeds:
        raise ValueError("a sweep needs at least one benchmark, one method and one seed "
                         "(--benchmarks, --methods, --seeds or the spec's keys).")
    bad = [b for b in spec.benchmarks if b not in FINITE]
    if bad:
        raise ValueError(f"unknown or non-finite benchmark(s) {bad}; a sweep runs {list(FINITE)} "
                         "(the vehicle has no exact model to score against).")
    if isinstance(spec.methods, dict):
        unknown = sorted(set(spec.methods) - set(spec.benchmarks))
        if unknown or not all(isinstance(v, list) and v for v in spec.methods.values()):
            raise ValueError(f"methods per benchmark must map benchmarks {spec.benchmarks} to non-empty lists, "
                             f"got {spec.methods!r}.")
    for m in _all_methods(spec):
        M.check_available(m)
    if not all(isinstance(s, int) and not isinstance(s, bool) for s in spec.seeds):
        raise ValueError(f"seeds must be integers, got {spec.seeds!r}.")
    unknown_m = sorted(set(spec.method_config) - set(_all_methods(spec)))
    if unknown_m:
        raise ValueError(f"method_config names {unknown_m}, which are not among the methods {_all_methods(spec)}.")
    # any method's field is accepted (one "config" may serve specs with other methods); typos are not
    known = set().union(*(M.config_fields(m) for m in M.method_names())) - {"benchmark", "seed", "env_kwargs"}
    for where, keys in [("config", spec.config), ("grid", spec.grid)] + [
            (f"method_config[{m}]", c) for m, c in spec.method_config.items()]:
        for k in keys:
            if not k.startswith(ENV_PREFIX) and k not in known:
                raise ValueError(f"{where}: no method's config has a field {k!r}; the fields are {sorted(known)} "
                                 f"and env.<benchmark argument>.")
    for k, values in spec.grid.items():
        if not isinstance(values, list) or not values:
            raise ValueError(f"grid[{k!r}] must be a non-empty list of values, got {values!r}.")


def expand(spec: SweepSpec) -> list[Trial]:
    """Every trial of ``spec``, in a fixed order (benchmark, method, threshold, grid, seed).

    Raises:
        ValueError: a one-line message for an unknown benchmark, method or field.
    """
    _validate(spec)
    trials, seen = [], set()
    for benchmark in spec.benchmarks:
        for method in _methods(spec, benchmark):
            fields = M.config_fields(method)
            axes = [(k, v) for k, v in spec.grid.items() if k.startswith(ENV_PREFIX) or k in fields]
            for threshold in _thresholds(spec, benchmark):
                for combo in itertools.product(*(v for _, v in axes)):
                    extra = tuple((k, v) for (k, _), v in zip(axes, combo))
                    over = {**spec.config, **spec.method_config.get(method, {}), **dict(extra)}
                    cfg_over, env_over = _split(over)
                    for seed in spec.seeds:
                        config = M.build_config(method, benchmark, seed=seed, threshold=threshold,
                                                overrides=cfg_over, env_kwargs=env_over).to_dict()
                        alpha = threshold if threshold is not None else config["env_kwargs"].get("alpha")
                        parts = [benchmark, method, "alpha=" + ("default" if alpha is None else _fmt(alpha))]
                        key = "/".join(parts + [f"{k}={_fmt(v)}" for k, v in extra] + [f"seed={seed}"])
                        if key not in seen:
                            seen.add(key)
                            trials.append(Trial(key, benchmark, method, seed, threshold, extra, config))
    return trials
