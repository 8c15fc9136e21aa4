"""Flags generated from the config dataclasses (safe_cce.utils.flags) and the parsers built with them."""
from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from safe_cce.cli import build_parser
from safe_cce.cli.common import CCE_CHOICES, CCE_HELP
from safe_cce.cli.train import CAC_FLAGS, CCE_ARGS, CCE_FLAGS, resolve_config
from safe_cce.utils.flags import add_config_flags, config_kwargs, field_help
from safe_cce.pipelines.config import EVALUATORS, FiniteCCEConfig
from safe_cce.pipelines.finite_cac import FiniteCACConfig
from safe_cce.pipelines.presets import cce_preset
from safe_cce.figures.common import CONFIG_FLAGS, config_from_args, finite_parser

FINITE = ("chain_walk", "random_mdp", "threshold_mdp")


@dataclass
class Demo:
    """A config for these tests.

    Args:
        steps: env steps per
            iteration (continued on the next line).
        low, high: the box, see :class:`~safe_cce.cac.ConstrainedActorCritic` and ``high``.
        share: 5% of the data.
        rates: step sizes, one per critic.
        shape: the grid.
        limit: a cap; None: no cap.
        strict: refuse ties.

    Returns:
        nothing: this entry is not a field.

    Examples:
        >>> Demo().steps
        10
    """

    steps: int = 10
    low: float = 0.0
    high: float = 1.0
    share: float = 0.05
    rates: list[float] = field(default_factory=lambda: [0.1, 0.2])
    shape: tuple[int, ...] = (3, 4)
    limit: int | None = None
    strict: bool = True
    name: str = "demo"
    table: dict = field(default_factory=dict)


def _parser(fields=None, **kw):
    p = argparse.ArgumentParser(prog="demo")
    return p, add_config_flags(p, Demo, fields, **kw)


def _help(p) -> str:
    return " ".join(p.format_help().split())


# ----------------------------------------------------------------------------- the module on a demo class
def test_help_comes_from_the_docstring():
    docs = field_help(Demo)
    assert docs["steps"] == "env steps per iteration (continued on the next line)"
    assert docs["low"] == docs["high"] == "the box, see ConstrainedActorCritic and high"
    assert "nothing" not in docs and "name" not in docs  # a Returns entry, an undocumented field
    p, _ = _parser()
    text = _help(p)
    assert "--steps STEPS env steps per iteration (continued on the next line) (default: 10)" in text
    assert "--share SHARE 5% of the data (default: 0.05)" in text  # % survives argparse's formatting
    assert "--name NAME name (default: demo)" in text  # no docstring entry: the field's name


def test_every_field_with_a_flag_form_and_its_default():
    p, names = _parser()
    assert names == ["steps", "low", "high", "share", "rates", "shape", "limit", "strict", "name"]  # no dict
    assert vars(p.parse_args([])) == {k: v for k, v in dataclasses.asdict(Demo()).items() if k != "table"}


def test_bool_field():
    p, _ = _parser(["strict"])
    assert p.parse_args([]).strict is True
    assert p.parse_args(["--no-strict"]).strict is False
    assert p.parse_args(["--no-strict", "--strict"]).strict is True
    assert _help(p).count("(default: True)") == 1  # BooleanOptionalAction adds no second default


def test_list_tuple_and_optional_fields():
    p, names = _parser(["rates", "shape", "limit"])
    args = p.parse_args(["--rates", "0.5", "1", "--shape", "2", "5", "7"])
    assert config_kwargs(args, Demo, names) == {"rates": [0.5, 1.0], "shape": (2, 5, 7), "limit": None}
    assert p.parse_args(["--limit", "3"]).limit == 3
    with pytest.raises(SystemExit):
        p.parse_args(["--shape", "2.5"])  # int elements
    with pytest.raises(SystemExit):
        p.parse_args(["--rates"])  # one or more


def test_defaults_choices_overrides_and_presets():
    p, _ = _parser(["steps", "name"], defaults={"steps": 3, "low": 9.0}, choices={"name": ["a", "b"]},
                   help_overrides={"steps": "iterations (default: %(default)s, the paper's)"})
    assert vars(p.parse_args([])) == {"steps": 3, "name": "demo"}  # "low" is not flagged here: ignored
    with pytest.raises(SystemExit):
        p.parse_args(["--name", "c"])
    assert "--steps STEPS iterations (default: 3, the paper's)" in _help(p)
    p, names = _parser(["steps", "low"], defaults={"steps": "10; fast 2"}, preset_defaults=True)
    assert vars(p.parse_args([])) == {"steps": None, "low": None}  # None: not given
    assert config_kwargs(p.parse_args(["--low", "0.5"]), Demo, names, omit_none=True) == {"low": 0.5}
    assert "(default: 10; fast 2)" in _help(p) and "(default: 0.0)" in _help(p)


def test_bad_uses_are_refused():
    p = argparse.ArgumentParser()
    with pytest.raises(ValueError, match="no field"):
        add_config_flags(p, Demo, ["stpes"])
    with pytest.raises(TypeError, match="table"):
        add_config_flags(p, Demo, ["table"])
    with pytest.raises(ValueError, match="defaults names"):
        add_config_flags(p, Demo, ["steps"], defaults={"gamma": 0.9})
    with pytest.raises(TypeError, match="dataclass"):
        add_config_flags(p, dict)
    with pytest.raises(ValueError, match="--high"):
        config_kwargs(argparse.Namespace(low=1.0), Demo, ["low", "high"])


# ----------------------------------------------------------------------------- FiniteCCEConfig
def _flags(names, values: dict) -> list[str]:
    out = []
    for name in names:
        flag, value = name.replace("_", "-"), values[name]
        if isinstance(value, bool):
            out.append(("--" if value else "--no-") + flag)
        else:
            out += ["--" + flag, *map(str, value if isinstance(value, list) else [value])]
    return out


def _non_default_argv() -> tuple[list[str], dict]:
    """A value unlike the default for every flagged FiniteCCEConfig field, as argv and as kwargs."""
    values = dict(benchmark="chain_walk", model="m.npz", seed=3, iterations=7, samples=12, elite_fraction=0.25,
                  evaluator="etd", lam=0.3, pt=0.2, ridge=0.01, step_size=0.5, data_steps=9, data_envs=4,
                  data_horizon=5, behaviour="lp-mixture", dataset="d", policy_features="chebyshev", order=3,
                  temperature=0.5, covariance="identity", init_std=2.0, min_std=0.1, smoothing=0.9,
                  std_smoothing=0.4, weighting="rank", infeasible_rank="violation", strict=False, margin=0.2,
                  confidence=0.9, certify=0.9, holdout_fraction=0.3, certificate_bound="robust", signal_range=[0.0, 1.0, -1.0, 2.0], cross_fit=True,
                  ladder=[1.3], ladder_iterations=0, ladder_steps=1,
                  anchor_count=4, anchor_rare="drop", device="cuda", bootstrap=0)
    return _flags(list(values), values), values


def test_round_trip_builds_the_config_direct_construction_builds():
    p = argparse.ArgumentParser()
    names = add_config_flags(p, FiniteCCEConfig, choices=CCE_CHOICES)
    assert set(names) == {f.name for f in dataclasses.fields(FiniteCCEConfig)} - {"env_kwargs"}
    argv, values = _non_default_argv()
    assert set(values) == set(names)
    base = FiniteCCEConfig()
    assert all(getattr(base, k) != v for k, v in values.items())  # every value is a change
    assert FiniteCCEConfig(**config_kwargs(p.parse_args(argv), FiniteCCEConfig, names)) == FiniteCCEConfig(**values)
    assert FiniteCCEConfig(**config_kwargs(p.parse_args([]), FiniteCCEConfig, names)) == base


def test_shared_choices_and_help_name_real_fields():
    fields = {f.name for f in dataclasses.fields(FiniteCCEConfig)}
    assert set(CCE_CHOICES) <= fields and set(CCE_HELP) <= fields
    assert CCE_CHOICES["evaluator"] == EVALUATORS
    for name, allowed in CCE_CHOICES.items():
        assert getattr(FiniteCCEConfig(), name) in allowed


# ----------------------------------------------------------------------------- the recipes
@pytest.mark.parametrize("name", FINITE)
def test_recipe_flags_default_to_the_recipe_settings(name, tmp_path):
    recipe = importlib.import_module(f"safe_cce.figures.{name}")
    p = finite_parser(recipe.__doc__, out=str(tmp_path / "run"), defaults=recipe.DEFAULTS)
    args = p.parse_args([])
    base = FiniteCCEConfig()
    for f in CONFIG_FLAGS:
        assert getattr(args, f) == recipe.DEFAULTS.get(f, getattr(base, f)), f
    # every setting a recipe changes can be changed back on its command line
    assert set(recipe.DEFAULTS) - set(CONFIG_FLAGS) <= {"gamma", "alpha", "confidence"}
    config = config_from_args(args, name, {})
    env = {k: recipe.DEFAULTS[k] for k in ("gamma", "alpha") if k in recipe.DEFAULTS}
    assert config == FiniteCCEConfig(benchmark=name, env_kwargs=env, **{k: v for k, v in recipe.DEFAULTS.items()
                                                                         if k not in env})


def test_recipe_flags_round_trip(tmp_path):
    import safe_cce.figures.threshold_mdp as recipe

    p = finite_parser(recipe.__doc__, out=str(tmp_path / "run"), defaults=recipe.DEFAULTS)
    _, values = _non_default_argv()
    names = [f for f in CONFIG_FLAGS if f not in ("dataset", "device")]  # both are checked: a folder, a GPU
    config = config_from_args(p.parse_args(_flags(names, values)), "threshold_mdp", {})
    expected = {f: values[f] for f in names}
    # etd has no standard error, so the recipe's confidence does not apply (see config_from_args)
    assert config == FiniteCCEConfig(benchmark="threshold_mdp", env_kwargs={"alpha": [0.0], "gamma": 0.9},
                                     confidence=None, **expected)


def test_recipe_flags_are_range_checked(tmp_path, capsys):
    p = finite_parser("doc", out=str(tmp_path / "run"), defaults={})
    with pytest.raises(SystemExit):
        p.parse_args(["--elite-fraction", "0"])
    assert "argument --elite-fraction: must be in (0, 1], got 0.0" in capsys.readouterr().err


def test_vehicle_flags_default_to_the_config():
    from safe_cce.figures.vehicle import CONFIG_FLAGS as VEHICLE_FLAGS, config_from_args as vehicle_config, parser
    from safe_cce.vehicle.pipeline import VehicleConfig

    assert vehicle_config(parser().parse_args([])) == VehicleConfig()
    args = parser().parse_args(["--samples", "15", "--policy", "network", "--min-ess", "0"])
    assert vehicle_config(args) == VehicleConfig(samples=15, policy="network", min_ess=0.0)
    assert set(VEHICLE_FLAGS) <= {f.name for f in dataclasses.fields(VehicleConfig)}


# ----------------------------------------------------------------------------- safe-cce train
def _train_args(algorithm, benchmark, tmp_path, *argv):
    return build_parser().parse_args(["train", algorithm, benchmark, "--out", str(tmp_path / "run"), *argv])


@pytest.mark.parametrize("benchmark", FINITE)
def test_train_defaults_are_the_presets(benchmark, tmp_path):
    args = _train_args("cce", benchmark, tmp_path)
    assert all(getattr(args, f) is None for f in CCE_FLAGS)  # not given: the preset decides
    config = resolve_config(FiniteCCEConfig, args, CCE_ARGS, cce_preset(benchmark))
    assert config == FiniteCCEConfig(benchmark=benchmark, env_kwargs={}, **cce_preset(benchmark))
    args = _train_args("cac", benchmark, tmp_path)
    assert all(getattr(args, f) is None for f in CAC_FLAGS)
    assert resolve_config(FiniteCACConfig, args, CAC_FLAGS, {}) == FiniteCACConfig(benchmark=benchmark, env_kwargs={})


def test_train_flags_round_trip(tmp_path):
    _, values = _non_default_argv()
    names = [f for f in CCE_FLAGS if f != "device"]
    args = _train_args("cce", "random_mdp", tmp_path, *_flags(names, values))
    expected = {f: values[f] for f in names}
    assert resolve_config(FiniteCCEConfig, args, CCE_ARGS, cce_preset("random_mdp")) == FiniteCCEConfig(
        benchmark="random_mdp", env_kwargs={}, **expected)
    cac = {"iterations": 4, "seed": 1, "steps_per_iteration": 20, "replicas": 2, "actor_every": 3,
           "perturbation": 0.5, "theta_max": 2.0, "lambda_max": 9.0}
    assert set(cac) == set(CAC_FLAGS)
    args = _train_args("cac", "chain_walk", tmp_path, *_flags(cac, cac))
    assert resolve_config(FiniteCACConfig, args, CAC_FLAGS, {}) == FiniteCACConfig(benchmark="chain_walk",
                                                                                   env_kwargs={}, **cac)


def test_train_cac_help_is_the_docstring(capsys):
    from safe_cce.cli import main

    assert main(["train", "cac", "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    for name in CAC_FLAGS:
        if name != "iterations":
            assert f"{field_help(FiniteCACConfig)[name]} (default: {getattr(FiniteCACConfig(), name)})" in out, name


def test_building_the_cli_parser_imports_no_torch():
    code = ("import sys; from safe_cce.cli import build_parser; p = build_parser(); p.format_help(); "
            "p.parse_args(['solve', 'chain_walk']); assert 'torch' not in sys.modules, 'torch imported'")
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=root, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
