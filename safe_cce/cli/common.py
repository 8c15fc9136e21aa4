"""What every ``safe-cce`` subcommand shares: the error type, names, flag helpers and printing."""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Sequence

# the one registry; it imports nothing, so a mistyped benchmark is answered before torch is loaded
from safe_cce.utils.registry import (ANCHOR_RARE, BENCHMARK_NAMES, CERTIFICATE_BOUNDS, EVALUATORS, FINITE_NAMES,
                                     MODEL_FILE_SUFFIXES)
from safe_cce.utils.formatting import fmt

__all__ = ["add_no_certify_flag", "CLIError", "BENCHMARK_NAMES", "FINITE_NAMES", "EVALUATORS", "CCE_CHOICES", "CCE_HELP", "fmt", "env_args", "check_benchmark",
           "make_env", "read_json", "add_env_arg", "print_run", "is_model_file", "env_kwargs_of", "warn"]

# FiniteCCEConfig's flags (safe_cce.utils.flags), shared by `safe-cce train cce` and the recipes:
# the allowed values of its string fields, and a command-line help text for the fields whose
# docstring entry is shared with others (e.g. "covariance, init_std, ...: search distribution")
CCE_CHOICES = {"evaluator": EVALUATORS, "behaviour": ("uniform", "lp-mixture", "benchmark"),
               "policy_features": ("onehot", "chebyshev"), "covariance": ("identity", "diagonal"),
               "weighting": ("uniform", "value", "rank"), "infeasible_rank": ("objective", "violation"),
               "anchor_rare": ANCHOR_RARE, "certificate_bound": CERTIFICATE_BOUNDS}
CCE_HELP = {
    "samples": "policy samples per CE iteration n_j",
    "elite_fraction": "rho, the elite fraction, in (0, 1]",
    "evaluator": "off-policy evaluator inside CCE (tabular: certainty equivalence from the data's counts; exact: "
                 "the model-based oracle, for ablations)",
    "lam": "ETD lambda, in [0, 1]",
    "pt": "PTD perturbation, in (0, 1)",
    "ridge": "ridge term of the closed-form solves",
    "data_steps": "behaviour transitions per trajectory (when collecting)",
    "data_envs": "behaviour trajectories (when collecting)",
    "data_horizon": "behaviour trajectory length before a reset (None: --data-steps)",
    "covariance": "search covariance: the paper's identity or a refit diagonal",
    "init_std": "initial search std",
    "min_std": "search std floor",
    "smoothing": "smoothing of the mean update in (0, 1]; 1 moves to the elite mean",
    "std_smoothing": "smoothing of the diagonal std refit in (0, 1]; lower shrinks slower",
    "weighting": "elite weights of the mean update",
    "infeasible_rank": "how infeasible samples fill the elite set (objective: the paper's)",
    "device": "torch device of the evaluator (cpu, cuda, cuda:N)",
}


class CLIError(Exception):
    """A user error with a message fit to print as it is."""


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def env_args(items: Sequence[str] | None) -> dict:
    """``--env-arg key=value`` items as a dict (values read as JSON, else as strings)."""
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise CLIError(f"--env-arg expects key=value (e.g. --env-arg gamma=0.95), got {item!r}.")
        out[key.strip().replace("-", "_")] = _parse_value(value)
    return out


def is_model_file(name: str) -> bool:
    """Whether a BENCHMARK argument names a model file of your own CMDP (``.pt`` / ``.npz``)."""
    return Path(name).suffix in MODEL_FILE_SUFFIXES


def check_benchmark(name: str, *, finite: bool = False, what: str = "", model_file: bool = True) -> None:
    """Refuse an unknown benchmark name or a missing model file (torch-free: before any slow import)."""
    if model_file and is_model_file(name):
        if not Path(name).is_file():
            raise CLIError(f"no model file at {name}; pass an existing .pt or .npz of your CMDP (envs.model_file), "
                           f"or a benchmark name ({', '.join(FINITE_NAMES)}).")
        return
    if name not in BENCHMARK_NAMES:
        files = " or a model file FILE.npz / FILE.pt of your own CMDP" if model_file else ""
        raise CLIError(f"unknown benchmark {name!r}; choose one of {sorted(BENCHMARK_NAMES)}{files}.")
    if finite and name not in FINITE_NAMES:
        raise CLIError(f"{what or 'this command'} needs a finite benchmark ({', '.join(FINITE_NAMES)}); "
                       f"{name!r} has no exact model.")


def warn(message: str) -> None:
    """A warning of the command line: one line on stderr (the run goes on)."""
    import sys

    print(f"safe-cce: warning: {message}", file=sys.stderr)


def _same(a: Any, b: Any) -> bool:
    as_list = lambda v: [float(x) for x in v] if isinstance(v, (list, tuple)) else [float(v)]  # noqa: E731
    try:
        return as_list(a) == as_list(b)
    except (TypeError, ValueError):
        return a == b


def env_kwargs_of(args, base: dict | None = None) -> dict:
    """The benchmark arguments of a command: ``base`` < ``--env-arg`` and the flags ``--gamma`` / ``--alpha``.

    One rule in every command: a flag and an ``--env-arg`` of the same setting must agree, else
    the command is refused naming both (neither silently wins).
    """
    given = env_args(getattr(args, "env_arg", None))
    kwargs = {**(base or {}), **given}
    for key in ("gamma", "alpha"):
        value = getattr(args, key, None)
        if value is None:
            continue
        if key in given and not _same(given[key], value):
            shown = " ".join(f"{v:g}" for v in value) if isinstance(value, list) else f"{value:g}"
            raise CLIError(f"--{key} {shown} and --env-arg {key}={json.dumps(given[key])} set the same setting to "
                           f"different values; give it once (--{key}, or --env-arg {key}=...).")
        kwargs[key] = value
    return kwargs


def make_env(name: str, kwargs: dict, **extra):
    """The env of a benchmark name or a model file, with the arguments checked, or a one-line CLIError."""
    from safe_cce.pipelines.checks import check_env_kwargs, check_model_memory

    check_benchmark(name)
    merged = {**kwargs, **extra}
    if is_model_file(name):
        from safe_cce.pipelines.config import FiniteCCEConfig
        from safe_cce.pipelines.finite_cce import make_finite_env

        try:
            return make_finite_env(FiniteCCEConfig(benchmark=Path(name).stem, model=name, env_kwargs=kwargs), **extra)
        except (TypeError, ValueError) as err:
            raise CLIError(str(err)) from None
    import safe_cce_envs as envs

    check_env_kwargs(name, merged)
    check_model_memory(name, merged)
    try:
        return envs.make(name, **merged)
    except (TypeError, ValueError) as err:
        raise CLIError(f"cannot build {name} with {dict(kwargs)}: {err}") from None


def read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise CLIError(f"no {what} at {path}.") from None
    except IsADirectoryError:
        raise CLIError(f"{what} {path} is a folder; pass a JSON file.") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CLIError(f"{what} {path} is not valid JSON ({err}).") from None


def add_env_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env-arg", action="append", metavar="KEY=VALUE", default=None,
                   help="benchmark constructor argument (repeatable; VALUE is read as JSON, else as a string), "
                        "e.g. --env-arg num_states=100 --env-arg initial_state=null")


def print_run(name: str, summary: dict, out: Path, files: Sequence[str]) -> None:
    """The headline lines of a finished training run."""
    from safe_cce.pipelines.summary import claim_lines, describe_lp

    print(
        f"[{name}] final exact V = {fmt(summary['final_exact_value'])}, G = {fmt(summary['final_exact_constraint'])} "
        f"(alpha {fmt(summary['thresholds'])}, feasible: {fmt(summary['final_feasible'])}); "
        f"{describe_lp(summary, fmt)}; {summary['iterations']} iterations in {summary['wall_seconds']:.1f} s"
    )
    if "certificate" in summary or (name == "cce" and "config" in summary):
        for line in claim_lines(summary):
            print(f"[{name}] {line}")
    if "final_estimate" in summary:
        from safe_cce.pipelines.summary import describe_final_estimate

        line = describe_final_estimate(summary)
        if line:
            print(f"[{name}] {line}")
    print(f"[{name}] outputs in {out}: {', '.join(files)}")


def add_no_certify_flag(parser: argparse.ArgumentParser) -> None:
    """``--no-certify``: no hold-out and no certificate (the paper's pipeline; nothing is claimed)."""
    parser.add_argument("--no-certify", action="store_true",
                        help="search on all the data and certify nothing (the paper's pipeline): the run then says "
                             "it is not certified")
