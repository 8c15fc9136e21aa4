"""``safe-cce train {cce,cac}``: a checkpointed, resumable training run on a finite benchmark."""
from __future__ import annotations

import argparse
import sys
import dataclasses
from pathlib import Path
from typing import Any, Callable

from safe_cce.cli.common import (CCE_CHOICES, CCE_HELP, add_no_certify_flag, FINITE_NAMES, CLIError, add_env_arg, check_benchmark, make_env,
                                 env_kwargs_of, is_model_file, print_run, read_json, warn)
from safe_cce.utils.flags import add_config_flags, config_kwargs
from safe_cce.pipelines.checks import CheckedArgumentParser

HELP = "train Off-Pol-CCE (offline) or constrained actor-critic (online)"

# the config fields each algorithm takes as flags (safe_cce.utils.flags); absent flags parse as None
CCE_FLAGS = ("iterations", "seed", "samples", "elite_fraction", "evaluator", "lam", "pt", "ridge", "data_steps",
             "data_envs", "data_horizon", "behaviour", "policy_features", "order", "temperature", "covariance",
             "init_std", "min_std", "smoothing", "std_smoothing", "weighting", "infeasible_rank", "margin", "confidence",
             "certify", "holdout_fraction", "certificate_bound", "signal_range", "cross_fit", "ladder",
             "ladder_iterations", "ladder_steps", "anchor_count", "anchor_rare", "bootstrap", "device")
CCE_ARGS = (*CCE_FLAGS, "dataset")  # every FiniteCCEConfig field set from the command line (--dataset by hand)
CAC_FLAGS = ("iterations", "seed", "steps_per_iteration", "replicas", "actor_every", "perturbation", "theta_max",
             "lambda_max")
_TRAIN_HELP = {"iterations": "training iterations (may grow on --resume)"}


class _DeferredFlagsParser(CheckedArgumentParser):
    """A parser whose ``add_flags(parser)`` runs on its first use: a parse, its help or its usage.

    The config flags are read from the config dataclasses, whose modules import torch; deferring
    them keeps ``safe-cce --help`` and the other subcommands from importing it.
    """

    add_flags: Callable[[argparse.ArgumentParser], None] | None = None

    def _add_deferred_flags(self) -> None:
        add, self.add_flags = self.add_flags, None
        if add is not None:
            add(self)

    def parse_known_args(self, args=None, namespace=None):
        args = list(sys.argv[1:] if args is None else args)
        if self.add_flags is not None and args and not args[0].startswith("-") and not {"-h", "--help"} & set(args):
            check_benchmark(args[0])  # a mistyped name is answered before the flags import torch
        self._add_deferred_flags()
        return super().parse_known_args(args, namespace)

    def format_usage(self) -> str:
        self._add_deferred_flags()
        return super().format_usage()

    def format_help(self) -> str:
        self._add_deferred_flags()
        return super().format_help()


def _env_flags(p: argparse.ArgumentParser) -> None:
    """``--gamma`` and ``--alpha``: the benchmark's unless given (they go into ``env_kwargs``)."""
    from safe_cce.pipelines.checks import env_parameters

    for flag, key, help, kw in (("--gamma", "gamma", "discount", {}),
                                ("--alpha", "alpha", "constraint thresholds, one per constraint", {"nargs": "+"})):
        # a default of None is drawn with the benchmark (scarce_cmdp's alpha, one per model seed)
        per = ", ".join(f"{b} {'per seed' if (d := env_parameters(b)[key][1]) is None else d}" for b in FINITE_NAMES)
        p.add_argument(flag, type=float, default=None, help=f"{help} (default: the benchmark's: {per})", **kw)


def _cce_flags(p: argparse.ArgumentParser) -> None:
    from safe_cce.pipelines.config import FiniteCCEConfig
    from safe_cce.pipelines.presets import CCE_PRESETS

    base = FiniteCCEConfig()

    def shown(name: str) -> str:  # the dataclass default, and the presets that differ from it
        per = [f"{b} {preset[name]}" for b, preset in sorted(CCE_PRESETS.items())
               if name in preset and preset[name] != getattr(base, name)]
        return f"{getattr(base, name)}" + (f"; {', '.join(per)}" if per else "")

    _env_flags(p)
    add_config_flags(p, FiniteCCEConfig, CCE_FLAGS, defaults={name: shown(name) for name in CCE_FLAGS},
                     choices=CCE_CHOICES, help_overrides={**CCE_HELP, **_TRAIN_HELP}, preset_defaults=True)
    add_no_certify_flag(p)


def _cac_flags(p: argparse.ArgumentParser) -> None:
    from safe_cce.pipelines.finite_cac import FiniteCACConfig

    _env_flags(p)
    add_config_flags(p, FiniteCACConfig, CAC_FLAGS, help_overrides=_TRAIN_HELP, preset_defaults=True)


def _add_common(p: argparse.ArgumentParser, add_flags: Callable[[argparse.ArgumentParser], None]) -> None:
    p.add_argument("benchmark", metavar="BENCHMARK", help=f"{', '.join(FINITE_NAMES)}, or a model file FILE.npz / "
                   "FILE.pt of your own CMDP (transition, reward, cost, initial, gamma, thresholds)")
    p.add_argument("--out", required=True, type=Path, help="output folder of the run")
    p.add_argument("--config", default=None, metavar="JSON",
                   help="settings from a JSON file (a summary.json's config, or a dict of fields); flags override it")
    add_env_arg(p)
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(handler=run, validate=validate)
    p.add_flags = add_flags


def add_parser(sub) -> None:
    p = sub.add_parser("train", help=HELP, description="Train on a finite benchmark; checkpointed every iteration "
                       "(--resume continues exactly). CCE's defaults are those of the benchmark's figure recipe "
                       "(safe_cce.pipelines.presets); alpha and gamma are the benchmark's own.")
    algos = p.add_subparsers(dest="algorithm", metavar="ALGORITHM", required=True, parser_class=_DeferredFlagsParser)
    c = algos.add_parser("cce", help="Off-Pol-CCE from a behaviour dataset (run_finite_cce)",
                         description="Off-Pol-CCE: constrained CEM over softmax policies, every sample evaluated "
                         "off-policy by --evaluator (its default is shown below) from one behaviour dataset. Writes metrics.csv, summary.json, "
                         "final_policy.pt, checkpoint.pt, value_constraint.png and dataset/ into --out.")
    _add_common(c, _cce_flags)
    c.add_argument("--dataset", default=None, help="a dataset folder (safe-cce collect); default: collect one into "
                   "OUT/dataset")
    a = algos.add_parser("cac", help="constrained actor-critic with SPSA (online, the paper's baseline)",
                         description="Constrained actor-critic (Bhatnagar 2010 reconstruction) on the simulator; "
                         "writes the same files as `train cce`.")
    _add_common(a, _cac_flags)
    a.set_defaults(dataset=None)


def _config_file(path: str | None, fields: set[str]) -> dict:
    """A config JSON (the ``config`` of a summary.json, or a bare field dict)."""
    if path is None:
        return {}
    data = read_json(Path(path), "config file")
    if isinstance(data, dict) and isinstance(data.get("config"), dict):
        data = data["config"]
    if not isinstance(data, dict):
        raise CLIError(f"config file {path} must hold a JSON object of settings.")
    unknown = sorted(set(data) - fields)
    if unknown:
        raise CLIError(f"config file {path} has unknown settings {unknown}; valid ones are {sorted(fields)}.")
    return data


def resolve_config(cls, args, flags, presets: dict) -> Any:
    """Settings in order: dataclass defaults < the benchmark's presets < --config file < flags.

    The env settings (alpha, gamma, ...) are the benchmark's unless the file or a flag sets them.
    """
    fields = {f.name for f in dataclasses.fields(cls)}
    values = {**cls().to_dict(), **{k: v for k, v in presets.items() if k in fields}}
    from_file = _config_file(args.config, fields)
    if "benchmark" in from_file and from_file["benchmark"] != args.benchmark:
        raise CLIError(f"config file {args.config} is for {from_file['benchmark']!r}, not {args.benchmark!r}.")
    env_kwargs = dict(from_file.pop("env_kwargs", {}) or {})
    values.update(from_file)
    given = config_kwargs(args, cls, flags, omit_none=True)
    if args.resume and "iterations" not in given and "iterations" not in from_file:
        given["iterations"] = _checkpoint_iterations(Path(args.out), values.get("iterations"))
    values.update(given)
    from safe_cce.pipelines.config import has_standard_error

    if "confidence" in fields and "confidence" not in given and "confidence" not in from_file \
            and not has_standard_error(values.get("evaluator", "")):
        values["confidence"] = None  # the preset's bound needs the tabular std; other evaluators use --margin
    env_kwargs = env_kwargs_of(args, env_kwargs)  # a flag and an --env-arg of one setting must agree
    values.update(benchmark=args.benchmark, env_kwargs=env_kwargs)
    if getattr(args, "no_certify", False):
        values["certify"] = None
    return cls(**values)


def _checkpoint_iterations(out: Path, default):
    """A resumed run keeps its own budget unless --iterations is given (the checkpoint's config says it)."""
    from safe_cce.trainers.checkpoint import load_checkpoint

    try:
        state = load_checkpoint(out / "checkpoint.pt")
    except (OSError, RuntimeError):
        return default  # open_run reports a missing or damaged checkpoint itself
    saved = (state.get("config") or {}).get("iterations") if isinstance(state, dict) else None
    return saved if isinstance(saved, int) else default


def _cli_words(err: FileExistsError) -> CLIError:
    """The library's refusal of a used --out in the command line's words (it says ``resume=True``)."""
    from safe_cce.trainers.runloop import RESUME_HINT

    return CLIError(str(err).replace(RESUME_HINT, "pass --resume to continue it (or --resume --iterations N to extend "
                                                  "it), or choose another --out."))


def _warn_no_op_cce(config, env) -> None:
    """Settings that train towards nothing: a margin no policy can meet (the LP at alpha - margin is infeasible)."""
    if not config.margin:
        return
    from safe_cce.cmdp.solvers import solve_cmdp_lp

    target = env.thresholds.double() - config.margin
    if not solve_cmdp_lp(env.model.to(dtype=env.thresholds.double().dtype), target).feasible:
        warn(f"--margin {config.margin:g} selects against alpha - margin = {[round(t, 4) for t in target.tolist()]}, "
             "which no policy meets (the exact LP there is infeasible): the run will return an infeasible policy; "
             "use a smaller --margin.")


def _figure(summary: dict, out: Path, name: str) -> str:
    from safe_cce.utils.plotting import plot_curves, value_constraint_panels
    from safe_cce.trainers.runloop import read_rows_csv

    rows = read_rows_csv(out / "metrics.csv")
    path = out / "value_constraint.png"
    plot_curves(path, value_constraint_panels({name: rows}, summary["thresholds"][0], summary["lp_value"]),
                title=f"{summary['benchmark']}: {name} (V and G of the learned policy)")
    return path.name


def _resolve(cls, args, flags, presets: dict):
    """The run's config; for a model file its stem names the benchmark and ``model`` is the file."""
    if not is_model_file(args.benchmark):
        return resolve_config(cls, args, flags, presets)
    from safe_cce_envs.model_file import load_model_file

    path = Path(args.benchmark)
    try:
        load_model_file(path)  # a malformed file fails here, before anything slow
    except ValueError as err:
        raise CLIError(str(err)) from None
    name, args.benchmark = args.benchmark, path.stem
    try:
        return dataclasses.replace(resolve_config(cls, args, flags, {}), model=str(path))  # no preset: the defaults
    finally:
        args.benchmark = name


def validate(args) -> None:
    """The torch-free checks, before anything is imported."""
    check_benchmark(args.benchmark)


def run(args) -> dict:
    check_benchmark(args.benchmark)  # before torch is imported
    if args.benchmark == "vehicle":
        raise CLIError(
            "`safe-cce train` runs the finite benchmarks (chain_walk, random_mdp, threshold_mdp); the vehicle "
            "(Fig. 9, CAC vs CCE with a neural policy) trains through its recipe: python -m recipes.vehicle --help"
        )
    from safe_cce.pipelines.checks import cac_config_warnings, check_cac_config, check_cce_config, check_resume_folder

    if args.resume:
        check_resume_folder(args.out, checkpoint=True)
    out = Path(args.out)
    files = ["metrics.csv", "summary.json", "final_policy.pt", "checkpoint.pt", "value_constraint.png"]
    if args.algorithm == "cce":
        from safe_cce.pipelines.config import FiniteCCEConfig
        from safe_cce.pipelines.finite_cce import run_finite_cce
        from safe_cce.pipelines.presets import cce_preset

        presets = {} if is_model_file(args.benchmark) else cce_preset(args.benchmark)
        config = _resolve(FiniteCCEConfig, args, CCE_ARGS, presets)
        check_cce_config(config)
        env = make_env(args.benchmark, config.env_kwargs)  # bad env arguments fail here, with context
        _warn_no_op_cce(config, env)
        try:  # the library checks --out first, before anything slow
            summary = run_finite_cce(config, out, resume=args.resume, progress=not args.no_progress)
        except FileExistsError as err:
            raise _cli_words(err) from None
        _figure(summary, out, "Off-Pol-CCE")
        print_run("cce", summary, out, files + ([] if config.dataset or config.evaluator == "exact" else ["dataset/"]))
        return summary
    from safe_cce.pipelines.finite_cac import FiniteCACConfig, run_finite_cac

    config = _resolve(FiniteCACConfig, args, CAC_FLAGS, {})
    check_cac_config(config)
    make_env(args.benchmark, config.env_kwargs)
    for line in cac_config_warnings(config):
        warn(line)
    try:
        summary = run_finite_cac(config, out, resume=args.resume, progress=not args.no_progress)
    except FileExistsError as err:
        raise _cli_words(err) from None
    _figure(summary, out, "CAC")
    print_run("cac", summary, out, files)
    return summary
