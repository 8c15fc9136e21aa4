"""``safe-cce train {cce,cac}``: a checkpointed, resumable training run on a finite benchmark."""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from safe_cce.cli.common import EVALUATORS, CLIError, add_env_arg, check_benchmark, make_env, print_run, read_json

HELP = "train Off-Pol-CCE (offline) or constrained actor-critic (online)"

# flag dest -> config field, per algorithm (None on the command line: not given)
CCE_FLAGS = ("iterations", "samples", "elite_fraction", "seed", "evaluator", "lam", "pt", "ridge", "data_steps",
             "data_envs", "data_horizon", "behaviour", "dataset", "policy_features", "order", "temperature",
             "covariance", "init_std", "min_std", "smoothing", "std_smoothing", "weighting", "infeasible_rank",
             "margin", "device", "bootstrap", "confidence")
CAC_FLAGS = ("iterations", "seed", "steps_per_iteration", "replicas", "actor_every", "perturbation", "theta_max",
             "lambda_max")


class _Default:
    """A flag's default, worked out only when ``--help`` is printed (it needs torch to import the configs)."""

    def __init__(self, algorithm: str, name: str) -> None:
        self.algorithm, self.name = algorithm, name

    def __str__(self) -> str:
        if self.name in ("gamma", "alpha"):
            from safe_cce.settings import env_parameters

            key = "gamma" if self.name == "gamma" else "alpha"
            per = {b: env_parameters(b)[key][1] for b in ("chain_walk", "random_mdp", "threshold_mdp")}
            return "the benchmark's: " + ", ".join(f"{b} {v}" for b, v in per.items())
        if self.algorithm == "cac":
            from safe_cce.finite_cac import FiniteCACConfig

            return str(getattr(FiniteCACConfig(), self.name))
        from safe_cce.experiment import FiniteCCEConfig
        from safe_cce.presets import CCE_PRESETS

        base = getattr(FiniteCCEConfig(), self.name)
        per = [f"{b} {p[self.name]}" for b, p in sorted(CCE_PRESETS.items()) if self.name in p and p[self.name] != base]
        return f"{base}" + (f"; {', '.join(per)}" if per else "")


def _flag(p: argparse.ArgumentParser, algorithm: str, flag: str, help: str, **kw) -> None:
    action = p.add_argument(flag, default=None, help=f"{help} (default: %(preset)s)", **kw)
    action.preset = _Default(algorithm, action.dest)


def _add_common(p: argparse.ArgumentParser, algorithm: str) -> None:
    p.add_argument("benchmark", metavar="BENCHMARK", help="chain_walk, random_mdp or threshold_mdp, or (cce) a model "
                   "file FILE.pt / FILE.npz of your own CMDP (transition, reward, cost, initial, gamma, thresholds)")
    p.add_argument("--out", required=True, type=Path, help="output folder of the run")
    p.add_argument("--config", default=None, metavar="JSON",
                   help="settings from a JSON file (a summary.json's config, or a dict of fields); flags override it")
    _flag(p, algorithm, "--iterations", "training iterations (may grow on --resume)", type=int)
    _flag(p, algorithm, "--seed", "seed of data collection and of the trainer", type=int)
    _flag(p, algorithm, "--gamma", "discount", type=float)
    _flag(p, algorithm, "--alpha", "constraint thresholds, one per constraint", type=float, nargs="+")
    add_env_arg(p)
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(handler=run)


def add_parser(sub) -> None:
    p = sub.add_parser("train", help=HELP, description="Train on a finite benchmark; checkpointed every iteration "
                       "(--resume continues exactly). CCE's defaults are those of the benchmark's figure recipe "
                       "(safe_cce.presets); alpha and gamma are the benchmark's own.")
    algos = p.add_subparsers(dest="algorithm", metavar="ALGORITHM", required=True)
    c = algos.add_parser("cce", help="Off-Pol-CCE from a behaviour dataset (run_finite_cce)",
                         description="Off-Pol-CCE: constrained CEM over softmax policies, every sample evaluated "
                         "off-policy (ETD/PTD) from one behaviour dataset. Writes metrics.csv, summary.json, "
                         "final_policy.pt, checkpoint.pt, value_constraint.png and dataset/ into --out.")
    _add_common(c, "cce")
    c.add_argument("--dataset", default=None, help="a dataset folder (safe-cce collect); default: collect one into "
                   "OUT/dataset")
    f = lambda *a, **k: _flag(c, "cce", *a, **k)  # noqa: E731
    f("--samples", "policy samples per CE iteration n_j", type=int)
    f("--elite-fraction", "rho, in (0, 1]", type=float)
    f("--evaluator", "off-policy evaluator (tabular: certainty equivalence from the data's counts); exact: the "
      "model-based oracle, for ablations", choices=EVALUATORS)
    f("--lam", "ETD lambda, in [0, 1]", type=float)
    f("--pt", "PTD perturbation, in (0, 1)", type=float)
    f("--ridge", "ridge term of the closed-form solves", type=float)
    f("--data-steps", "behaviour steps per env copy (when collecting)", type=int)
    f("--data-envs", "behaviour env copies (when collecting)", type=int)
    f("--data-horizon", "behaviour trajectory length (None: --data-steps)", type=int)
    f("--behaviour", "behaviour policy (when collecting)", choices=("uniform", "lp-mixture"))
    f("--policy-features", "policy features", choices=("onehot", "chebyshev"))
    f("--order", "Chebyshev order", type=int)
    f("--temperature", "softmax temperature tau", type=float)
    f("--covariance", "search covariance", choices=("identity", "diagonal"))
    f("--init-std", "initial search std", type=float)
    f("--min-std", "search std floor", type=float)
    f("--smoothing", "mean smoothing in (0, 1]; 1: move to the elite mean", type=float)
    f("--std-smoothing", "smoothing of the diagonal std refit in (0, 1]", type=float)
    f("--weighting", "elite weights", choices=("uniform", "value", "rank"))
    f("--infeasible-rank", "how infeasible samples fill the elite set", choices=("objective", "violation"))
    f("--margin", "learn against alpha - margin (>= 0; to loosen the constraint raise --alpha)", type=float)
    f("--confidence", "test feasibility on the upper bound G + z std at this one-sided level in [0.5, 1) (tabular "
      "evaluator; None: off)", type=float)
    f("--bootstrap", "bootstrap replicates of the final estimate's sampling error (0: off)", type=int)
    f("--device", "torch device of the evaluator (cpu, cuda, cuda:N)")
    a = algos.add_parser("cac", help="constrained actor-critic with SPSA (online, the paper's baseline)",
                         description="Constrained actor-critic (Bhatnagar 2010 reconstruction) on the simulator; "
                         "writes the same files as `train cce`.")
    _add_common(a, "cac")
    g = lambda *a_, **k: _flag(a, "cac", *a_, **k)  # noqa: E731
    g("--steps-per-iteration", "env steps per iteration", type=int)
    g("--replicas", "independent replicas R", type=int)
    g("--actor-every", "env steps between actor moves", type=int)
    g("--perturbation", "SPSA perturbation delta", type=float)
    g("--theta-max", "theta box half-width", type=float)
    g("--lambda-max", "multiplier cap", type=float)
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
    given = {name: getattr(args, name) for name in flags if getattr(args, name, None) is not None}
    values.update(given)
    from safe_cce.experiment import has_standard_error

    if "confidence" in fields and "confidence" not in given and "confidence" not in from_file \
            and not has_standard_error(values.get("evaluator", "")):
        values["confidence"] = None  # the preset's bound needs the tabular std; other evaluators use --margin
    if args.gamma is not None:
        env_kwargs["gamma"] = args.gamma
    if args.alpha is not None:
        env_kwargs["alpha"] = args.alpha
    from safe_cce.cli.common import env_args

    env_kwargs.update(env_args(args.env_arg))
    values.update(benchmark=args.benchmark, env_kwargs=env_kwargs)
    return cls(**values)


def _figure(summary: dict, out: Path, name: str) -> str:
    from safe_cce.plotting import plot_curves, value_constraint_panels
    from safe_cce.runloop import read_rows_csv

    rows = read_rows_csv(out / "metrics.csv")
    path = out / "value_constraint.png"
    plot_curves(path, value_constraint_panels({name: rows}, summary["thresholds"][0], summary["lp_value"]),
                title=f"{summary['benchmark']}: {name} (V and G of the learned policy)")
    return path.name


def _model_file_run(args, out: Path, files: list[str]) -> dict:
    """``train cce FILE.npz``: a user's CMDP from a model file (no preset: the dataclass defaults)."""
    from envs.model_file import load_model_file
    from safe_cce.experiment import FiniteCCEConfig, run_finite_cce
    from safe_cce.settings import check_cce_config

    path = Path(args.benchmark)
    try:
        load_model_file(path)  # a malformed file fails here, before anything slow
    except ValueError as err:
        raise CLIError(str(err)) from None
    name = args.benchmark
    args.benchmark = path.stem
    config = dataclasses.replace(resolve_config(FiniteCCEConfig, args, CCE_FLAGS, {}), model=str(path))
    args.benchmark = name
    check_cce_config(config)
    summary = run_finite_cce(config, out, resume=args.resume, progress=not args.no_progress)
    _figure(summary, out, "Off-Pol-CCE")
    print_run("cce", summary, out, files + ([] if config.dataset else ["dataset/"]))
    return summary


def run(args) -> dict:
    from safe_cce.settings import check_cac_config, check_cce_config, check_resume_folder

    if args.algorithm == "cce" and Path(args.benchmark).suffix in (".pt", ".npz"):
        if args.resume:
            check_resume_folder(args.out, checkpoint=True)
        return _model_file_run(args, Path(args.out), ["metrics.csv", "summary.json", "final_policy.pt",
                                                      "checkpoint.pt", "value_constraint.png"])
    check_benchmark(args.benchmark)
    if args.benchmark == "vehicle":
        raise CLIError(
            "`safe-cce train` runs the finite benchmarks (chain_walk, random_mdp, threshold_mdp); the vehicle "
            "(Fig. 9, CAC vs CCE with a neural policy) trains through its recipe: python -m recipes.vehicle --help"
        )
    if args.resume:
        check_resume_folder(args.out, checkpoint=True)
    out = Path(args.out)
    files = ["metrics.csv", "summary.json", "final_policy.pt", "checkpoint.pt", "value_constraint.png"]
    if args.algorithm == "cce":
        from safe_cce.experiment import FiniteCCEConfig, run_finite_cce
        from safe_cce.presets import cce_preset

        config = resolve_config(FiniteCCEConfig, args, CCE_FLAGS, cce_preset(args.benchmark))
        check_cce_config(config)
        make_env(config.benchmark, config.env_kwargs)  # bad env arguments fail here, with context
        summary = run_finite_cce(config, out, resume=args.resume, progress=not args.no_progress)
        _figure(summary, out, "Off-Pol-CCE")
        print_run("cce", summary, out, files + ([] if config.dataset or config.evaluator == "exact" else ["dataset/"]))
        return summary
    from safe_cce.finite_cac import FiniteCACConfig, run_finite_cac

    config = resolve_config(FiniteCACConfig, args, CAC_FLAGS, {})
    check_cac_config(config)
    make_env(config.benchmark, config.env_kwargs)
    summary = run_finite_cac(config, out, resume=args.resume, progress=not args.no_progress)
    _figure(summary, out, "CAC")
    print_run("cac", summary, out, files)
    return summary
