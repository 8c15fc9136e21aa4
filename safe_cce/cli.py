"""The ``safe-cce`` command line (also ``python -m safe_cce``).

::

    safe-cce collect  BENCHMARK --steps T [--envs B] [--behaviour uniform] [--seed S] --out DIR
    safe-cce train    {cce,cac} BENCHMARK --out DIR [--dataset DIR] [--iterations N] [--resume]
    safe-cce evaluate POLICY.pt [--benchmark NAME] [--monte-carlo]
    safe-cce solve    BENCHMARK
    safe-cce reproduce --out DIR [--quick] [--only NAME ...]

Every subcommand has ``--help``. The commands are thin layers over the library, the same
functions the recipes use: :func:`safe_cce.datasets.collect_benchmark` and
:meth:`~safe_cce.data.BehaviourDataset.save` (collect), :func:`safe_cce.experiment.run_finite_cce`
(train cce), :class:`safe_cce.cac.ConstrainedActorCritic` through :func:`run_finite_cac`
(train cac), :func:`safe_cce.exact.evaluate_policy` / :func:`safe_cce.evaluation.rollout_returns`
(evaluate), :func:`safe_cce.solvers.solve_cmdp_lp` (solve) and each recipe's ``main(argv)``
(reproduce). :func:`main` returns an exit status and prints a one-line ``safe-cce: error: ...``
for bad input (``--traceback`` shows the Python traceback instead); :func:`run` returns the
command's result and raises.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib
import importlib.util
import json
import math
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

__all__ = ["main", "run", "build_parser", "FiniteCACConfig", "run_finite_cac", "RECIPES", "BENCHMARK_NAMES"]

# kept static so that `safe-cce --help` does not import torch; tests check it equals envs.BENCHMARKS
BENCHMARK_NAMES = ("chain_walk", "random_mdp", "threshold_mdp", "vehicle")
FINITE_NAMES = ("chain_walk", "random_mdp", "threshold_mdp")
EVALUATORS = ("tabular", "tabular-td0", "etd", "etd-lstd", "ptd", "ptd-lstd", "exact")


class CLIError(Exception):
    """A user error with a message fit to print as it is."""


# =============================================================================== helpers
def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return "nan" if isinstance(v, float) and math.isnan(v) else f"{v:.{digits}g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x, digits) for x in v) + "]"
    return str(v)


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _env_args(items: Sequence[str] | None) -> dict:
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise CLIError(f"--env-arg expects key=value (e.g. --env-arg gamma=0.95), got {item!r}.")
        out[key.strip().replace("-", "_")] = _parse_value(value)
    return out


def _check_benchmark(name: str, *, finite: bool = False, what: str = "") -> None:
    import envs

    if name not in envs.BENCHMARKS:
        raise CLIError(f"unknown benchmark {name!r}; choose one of {sorted(envs.BENCHMARKS)}.")
    if finite and not issubclass(envs.BENCHMARKS[name], envs.FiniteCMDPEnv):
        raise CLIError(f"{what or 'this command'} needs a finite benchmark ({', '.join(FINITE_NAMES)}); "
                       f"{name!r} has no exact model.")


def _check_env_kwargs(name: str, kwargs: dict) -> None:
    """Reject constructor arguments the benchmark does not take, naming the ones it does."""
    import inspect

    import envs

    params = inspect.signature(envs.BENCHMARKS[name].__init__).parameters
    allowed = [p for p in params if p != "self" and params[p].kind not in (inspect.Parameter.VAR_KEYWORD,
                                                                          inspect.Parameter.VAR_POSITIONAL)]
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        raise CLIError(f"benchmark {name!r} takes no argument {unknown}; its arguments are {allowed}.")


def _make_env(name: str, kwargs: dict, **extra):
    import envs

    _check_benchmark(name)
    merged = {**kwargs, **extra}
    _check_env_kwargs(name, merged)
    try:
        return envs.make(name, **merged)
    except (TypeError, ValueError) as err:
        given = {k: v for k, v in kwargs.items()}
        raise CLIError(f"cannot build {name} with {given}: {err}") from None


def _recipe_defaults(benchmark: str) -> dict:
    """The figure recipe's defaults for ``benchmark`` (recipes/<benchmark>.py ``DEFAULTS``), if any."""
    try:
        module = importlib.import_module(f"recipes.{benchmark}")
    except ImportError:
        return {}
    return dict(getattr(module, "DEFAULTS", {}))


def _read_json(path: Path, what: str) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise CLIError(f"no {what} at {path}.") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CLIError(f"{what} {path} is not valid JSON ({err}).") from None


def _print_run(name: str, summary: dict, out: Path) -> None:
    print(
        f"[{name}] final exact V = {_fmt(summary['final_exact_value'])}, G = {_fmt(summary['final_exact_constraint'])} "
        f"(alpha {_fmt(summary['thresholds'])}, feasible: {_fmt(summary['final_feasible'])}); LP optimum "
        f"V* = {_fmt(summary['lp_value'])}, gap {_fmt(summary['optimality_gap'])}; "
        f"{summary['iterations']} iterations in {summary['wall_seconds']:.1f} s"
    )
    if "final_estimate" in summary:
        from safe_cce.experiment import describe_final_estimate

        line = describe_final_estimate(summary)
        if line:
            print(f"[{name}] {line}")
    print(f"[{name}] outputs in {out}: metrics.csv, summary.json, final_policy.pt, checkpoint.pt")


# =============================================================================== collect
def cmd_collect(args) -> dict:
    from safe_cce.data import METADATA_FILE
    from safe_cce.datasets import collect_benchmark

    _check_benchmark(args.benchmark)
    kwargs = _env_args(args.env_arg)
    _check_env_kwargs(args.benchmark, kwargs)
    out = Path(args.out)
    if (out / METADATA_FILE).is_file() and not args.force:
        raise CLIError(f"{out} already holds a dataset; pass --force to overwrite it or choose another --out.")
    if args.force:
        import shutil

        for stale in (out / METADATA_FILE, out / "buffer"):
            if stale.is_dir():
                shutil.rmtree(stale)
            elif stale.exists():
                stale.unlink()
    start = time.perf_counter()
    dataset = collect_benchmark(args.benchmark, steps=args.steps, envs=args.envs, behaviour=args.behaviour,
                                seed=args.seed, horizon=args.horizon, env_kwargs=kwargs,
                                progress=not args.no_progress)
    dataset.save(out)
    result = {"path": str(out), "benchmark": args.benchmark, "transitions": len(dataset),
              "envs": args.envs, "steps": args.steps, "behaviour": args.behaviour, "seed": args.seed,
              "seconds": time.perf_counter() - start}
    print(f"collected {len(dataset)} transitions on {args.benchmark} ({args.envs} x {args.steps} steps, "
          f"{args.behaviour} behaviour, seed {args.seed}) in {result['seconds']:.1f} s -> {out}")
    if args.benchmark in FINITE_NAMES:
        print(f"train on it with: safe-cce train cce {args.benchmark} --dataset {out} --out runs/{args.benchmark}")
    return result


# =============================================================================== train cce
# flags -> FiniteCCEConfig fields (None: not given on the command line)
_CCE_FLAGS = {
    "iterations": "iterations", "samples": "samples", "elite_fraction": "elite_fraction", "seed": "seed",
    "evaluator": "evaluator", "lam": "lam", "pt": "pt", "ridge": "ridge", "data_steps": "data_steps",
    "data_envs": "data_envs", "data_horizon": "data_horizon", "behaviour": "behaviour", "dataset": "dataset",
    "policy_features": "policy_features", "order": "order", "temperature": "temperature",
    "covariance": "covariance", "init_std": "init_std", "min_std": "min_std", "smoothing": "smoothing",
    "std_smoothing": "std_smoothing", "weighting": "weighting", "infeasible_rank": "infeasible_rank", "margin": "margin",
    "device": "device", "bootstrap": "bootstrap", "confidence": "confidence",
}
_CAC_FLAGS = {
    "iterations": "iterations", "seed": "seed", "steps_per_iteration": "steps_per_iteration",
    "replicas": "replicas", "actor_every": "actor_every", "perturbation": "perturbation",
    "theta_max": "theta_max", "lambda_max": "lambda_max",
}


def _config_file(path: str | None, fields: set[str]) -> dict:
    """A config JSON (the ``config`` of a summary.json, or a bare field dict)."""
    if path is None:
        return {}
    data = _read_json(Path(path), "config file")
    if isinstance(data, dict) and isinstance(data.get("config"), dict):
        data = data["config"]
    if not isinstance(data, dict):
        raise CLIError(f"config file {path} must hold a JSON object of settings.")
    unknown = sorted(set(data) - fields)
    if unknown:
        raise CLIError(f"config file {path} has unknown settings {unknown}; valid ones are {sorted(fields)}.")
    return data


def _resolve(cls, args, flags: dict[str, str], *, recipe_settings: bool) -> Any:
    """Settings in order: dataclass defaults < recipe defaults < --config file < flags.

    The recipe's env defaults (alpha, gamma) always apply; its training settings only when
    ``recipe_settings`` (they are CCE settings).
    """
    fields = {f.name for f in dataclasses.fields(cls)}
    base = cls().to_dict()
    defaults = _recipe_defaults(args.benchmark)
    env_kwargs = {k: defaults.pop(k) for k in ("alpha", "gamma") if k in defaults}
    values = {**base, **({k: v for k, v in defaults.items() if k in fields} if recipe_settings else {})}
    from_file = _config_file(args.config, fields)
    if "benchmark" in from_file and from_file["benchmark"] != args.benchmark:
        raise CLIError(f"config file {args.config} is for {from_file['benchmark']!r}, not {args.benchmark!r}.")
    env_kwargs.update(from_file.pop("env_kwargs", {}) or {})
    values.update(from_file)
    for flag, name in flags.items():
        v = getattr(args, flag, None)
        if v is not None:
            values[name] = v
    if args.gamma is not None:
        env_kwargs["gamma"] = args.gamma
    if args.alpha is not None:
        env_kwargs["alpha"] = args.alpha
    env_kwargs.update(_env_args(args.env_arg))
    _check_env_kwargs(args.benchmark, env_kwargs)
    values.update(benchmark=args.benchmark, env_kwargs=env_kwargs)
    return cls(**values)


def cmd_train(args) -> dict:
    _check_benchmark(args.benchmark)
    if args.benchmark == "vehicle":
        raise CLIError(
            "`safe-cce train` runs the finite benchmarks (chain_walk, random_mdp, threshold_mdp); the vehicle "
            "(Fig. 9, CAC vs CCE with a neural policy) trains through its recipe: python -m recipes.vehicle --help"
        )
    if args.algorithm == "cce":
        from safe_cce.experiment import FiniteCCEConfig, run_finite_cce

        config = _resolve(FiniteCCEConfig, args, _CCE_FLAGS, recipe_settings=True)
        _make_env(config.benchmark, config.env_kwargs)  # bad env arguments fail here, with context
        summary = run_finite_cce(config, Path(args.out), resume=args.resume, progress=not args.no_progress)
        _print_run("cce", summary, Path(args.out))
        return summary
    if getattr(args, "dataset", None):
        raise CLIError("CAC learns online from the simulator: --dataset applies to `train cce` only.")
    config = _resolve(FiniteCACConfig, args, _CAC_FLAGS, recipe_settings=False)
    summary = run_finite_cac(config, Path(args.out), resume=args.resume, progress=not args.no_progress)
    _print_run("cac", summary, Path(args.out))
    return summary


# =============================================================================== train cac
@dataclass
class FiniteCACConfig:
    """Settings of one constrained actor-critic run on a finite benchmark (JSON-serialisable).

    Args:
        benchmark, env_kwargs: the benchmark and its constructor arguments.
        seed: seeds the trainer's action and perturbation draws.
        iterations: trainer steps; each runs ``steps_per_iteration`` env steps of every copy.
        replicas: independent CAC replicas R (the env runs 2R copies: nominal and perturbed).
        actor_every, perturbation, theta_max, lambda_max: as in
            :class:`~safe_cce.cac.ConstrainedActorCritic` (its default step-size schedules).
    """

    benchmark: str = "random_mdp"
    env_kwargs: dict = field(default_factory=dict)
    seed: int = 0
    iterations: int = 100
    steps_per_iteration: int = 1000
    replicas: int = 1
    actor_every: int = 100
    perturbation: float = 1.5
    theta_max: float = 3.0
    lambda_max: float = 100.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def run_finite_cac(config: FiniteCACConfig, out: str | Path, *, resume: bool = False, progress: bool = False) -> dict:
    """Run (or resume) CAC on a finite benchmark, writing the same files as ``run_finite_cce``.

    ``metrics.csv`` has per iteration the env steps used, the critics' estimates, the
    multipliers and the exact V and G of the nominal policies (mean over replicas);
    ``final_policy.pt`` holds ``"probs"`` (replica 0's table) and ``"probs_replicas"``. The
    checkpoint (every iteration) includes the env's state and generators, so a resumed run
    continues exactly.
    """

    import torch

    from safe_cce.cac import ConstrainedActorCritic
    from safe_cce.checkpoint import load_checkpoint
    from safe_cce.runloop import run_checkpointed
    from safe_cce.exact import evaluate_policy
    from safe_cce.features import OneHotFeatures
    from safe_cce.policies import SoftmaxPopulation
    from safe_cce.solvers import solve_cmdp_lp

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    state, rows = None, []
    if resume and ckpt_path.is_file():
        state = load_checkpoint(ckpt_path)
        saved = dict(state["config"], iterations=config.iterations)
        if saved != config.to_dict():
            diff = {k: (saved.get(k), v) for k, v in config.to_dict().items() if saved.get(k) != v}
            raise ValueError(f"--resume with a different configuration than the checkpoint: {diff}")
        rows = state["rows"]
    elif ckpt_path.is_file():
        raise FileExistsError(f"{out} already holds a run; pass resume=True (--resume) or choose another --out.")
    if config.replicas < 1:
        raise ValueError(f"replicas must be >= 1, got {config.replicas}.")

    env = _make_env(config.benchmark, config.env_kwargs, batch_size=[2 * config.replicas])
    S, A, K = env.num_states, env.num_actions, env.num_constraints
    features = OneHotFeatures(S)
    cac = ConstrainedActorCritic(
        env, SoftmaxPopulation(features, A), features, seed=config.seed, actor_every=config.actor_every,
        steps_per_iteration=config.steps_per_iteration, perturbation=config.perturbation,
        theta_max=config.theta_max, lambda_max=config.lambda_max,
    )
    if state is not None:
        cac.load_state_dict(state["trainer"])
    elapsed = state["elapsed"] if state is not None else 0.0
    model64 = env.model.to(dtype=torch.float64)
    def make_row(m) -> dict:
        exact = evaluate_policy(model64, cac.policy_table(S).double())
        row = {"iteration": int(m["iteration"]) + 1, "env_steps": int(m["env_steps"]),
               "estimated_value": float(m["value_estimate"])}
        row.update({f"estimated_constraint_{k}": float(m["constraint_estimate"][k]) for k in range(K)})
        row["exact_value"] = float(exact["value"].mean())
        row.update({f"exact_constraint_{k}": float(exact["constraint"][..., k].mean()) for k in range(K)})
        row.update({f"multiplier_{k}": float(m["multiplier"][k]) for k in range(K)})
        return row

    elapsed = run_checkpointed(
        cac, config.iterations, ckpt_path, config=config.to_dict(), make_row=make_row, rows=rows,
        elapsed=elapsed, metrics_csv=out / "metrics.csv", progress=progress, desc=f"cac {config.benchmark}",
    )

    tables = cac.policy_table(S).double()
    final = evaluate_policy(model64, tables)
    lp = solve_cmdp_lp(model64, env.thresholds.double())
    value = float(final["value"][0])
    constraint = [float(c) for c in final["constraint"][0]]
    alpha = env.thresholds.tolist()
    summary = {
        "benchmark": config.benchmark, "algorithm": "cac", "config": config.to_dict(), "env": env.config,
        "seed": config.seed, "iterations": cac.iteration, "env_steps": cac.env_steps, "wall_seconds": elapsed,
        "thresholds": alpha, "maximize": model64.maximize,
        "final_exact_value": value, "final_exact_constraint": constraint,
        "final_feasible": all(c <= a + 1e-9 for c, a in zip(constraint, alpha)),
        "replica_exact_values": [float(v) for v in final["value"]],
        "replica_exact_constraints": final["constraint"].tolist(),
        "final_multiplier": cac.multiplier[0].tolist(),
        "lp_value": lp.value, "lp_constraint": None if lp.constraint is None else lp.constraint.tolist(),
        "optimality_gap": value - lp.value if lp.feasible else math.nan,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    torch.save({"probs": tables[0].float(), "probs_replicas": tables.float(), "theta": cac.theta.clone(),
                "multiplier": cac.multiplier.clone(), "config": config.to_dict(), "algorithm": "cac"},
               out / "final_policy.pt")
    return summary


# =============================================================================== evaluate
def _load_policy(path: Path) -> dict:
    import torch

    if not path.is_file():
        raise CLIError(f"no policy file at {path}.")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # noqa: BLE001 - unpickling fails in many ways, all meaning "unreadable"
        raise CLIError(f"cannot read policy file {path}: {type(err).__name__}: {err} "
                       "(truncated, or not written by torch.save?)") from None
    if isinstance(obj, torch.Tensor):
        obj = {"probs": obj}
    if not isinstance(obj, dict) or not ({"probs", "actor"} & set(obj) or _is_vehicle_recipe_policy(obj)):
        keys = sorted(obj) if isinstance(obj, dict) else type(obj).__name__
        raise CLIError(f"policy file {path} holds {keys}; expected a dict with 'probs' (a [S, A] table, as in "
                       "final_policy.pt), 'actor' (a TorchRL actor module), or 'theta' with the vehicle recipe's "
                       "config, or a bare [S, A] tensor.")
    return obj


def _is_vehicle_recipe_policy(obj: dict) -> bool:
    """A final_policy.pt of recipes.vehicle: {"theta", "config": VehicleConfig.to_dict()}."""
    cfg = obj.get("config")
    return "theta" in obj and isinstance(cfg, dict) and {"start", "hidden", "factorized", "mc_runs"} <= set(cfg)


def _vehicle_recipe_monte_carlo(policy: dict, kwargs: dict, args) -> dict:
    """Monte Carlo of a recipes.vehicle policy with the recipe's own evaluation (beta on its start state)."""
    try:
        from safe_cce.vehicle_experiment import VehicleConfig, make_vehicle_env, monte_carlo, vehicle_policy

        vc = VehicleConfig(**{**policy["config"], "env_kwargs": {**policy["config"].get("env_kwargs", {}), **kwargs}})
        population = vehicle_policy(make_vehicle_env(vc, 1), hidden=vc.hidden, factorized=vc.factorized,
                                    temperature=vc.temperature, seed=vc.seed)
    except (ImportError, TypeError) as err:
        raise CLIError(f"cannot rebuild the vehicle recipe's policy ({err}); this safe_cce does not match the "
                       "recipe that wrote the file.") from None
    seed = vc.seed if args.seed is None else args.seed
    r = monte_carlo(vc, population.actor(policy["theta"]), runs=args.episodes, steps=args.steps, seed=seed)
    return {"episodes": args.episodes, "steps": int(r["value_curve"].shape[-1]), "seed": seed,
            "value": float(r["value_mean"]), "value_sem": float(r["value_se"]),
            "constraint": r["constraint_mean"].tolist(), "constraint_sem": r["constraint_se"].tolist(),
            "start_state": list(vc.start)}


def cmd_evaluate(args) -> dict:
    import torch

    from safe_cce.evaluation import rollout_returns, table_actor

    path = Path(args.policy)
    policy = _load_policy(path)
    cfg = policy.get("config") if isinstance(policy.get("config"), dict) else {}
    vehicle_recipe = _is_vehicle_recipe_policy(policy) and not ({"probs", "actor"} & set(policy))
    trained_on = "vehicle" if vehicle_recipe else cfg.get("benchmark")
    benchmark = args.benchmark or trained_on
    if benchmark is None:
        raise CLIError(f"{path} does not say which benchmark it was trained on: pass --benchmark NAME.")
    _check_benchmark(benchmark)
    if trained_on is not None and args.benchmark is not None and args.benchmark != trained_on:
        raise CLIError(f"{path} was trained on {trained_on!r}, not {args.benchmark!r} (drop --benchmark to use "
                       f"{trained_on!r}).")
    kwargs = dict(cfg.get("env_kwargs") or {}) if trained_on == benchmark else {}
    kwargs.update(_env_args(args.env_arg))
    if vehicle_recipe:
        print(f"policy {path} (recipes.vehicle) on vehicle")
        mc = _vehicle_recipe_monte_carlo(policy, _env_args(args.env_arg), args)
        print(f"  Monte Carlo from the start state {_fmt(mc['start_state'], 3)} ({mc['episodes']} paths x "
              f"{mc['steps']} steps, seed {mc['seed']}): V = {_fmt(mc['value'])} +- {_fmt(mc['value_sem'], 2)}   "
              f"G = {_fmt(mc['constraint'])} +- {_fmt(mc['constraint_sem'], 2)}")
        result = {"policy": str(path), "benchmark": "vehicle", "algorithm": "recipes.vehicle", "monte_carlo": mc}
        if args.json:
            print(json.dumps(result, indent=2, default=str))
        return result
    env = _make_env(benchmark, kwargs)
    finite = hasattr(env, "model")
    result: dict[str, Any] = {"policy": str(path), "benchmark": benchmark, "env_kwargs": kwargs,
                              "algorithm": policy.get("algorithm", "cce" if cfg else None),
                              "thresholds": env.thresholds.tolist(),
                              "maximize": bool(getattr(getattr(env, "model", None), "maximize", True))}
    probs = policy.get("probs")
    if probs is not None and not isinstance(probs, torch.Tensor):
        raise CLIError(f"'probs' in {path} must be a tensor [S, A]; got {type(probs).__name__}.")
    print(f"policy {path} on {benchmark} {kwargs if kwargs else ''}".rstrip())
    alpha = result["thresholds"]
    if finite:
        from safe_cce.exact import evaluate_policy
        from safe_cce.solvers import solve_cmdp_lp

        if probs is None:
            raise CLIError(f"{path} has no 'probs' table: exact evaluation on a finite benchmark needs one [S, A].")
        model = env.model.to(dtype=torch.float64)
        exact = evaluate_policy(model, probs.double())
        V, G = float(exact["value"]), [float(g) for g in exact["constraint"]]
        feasible = all(g <= a + 1e-9 for g, a in zip(G, alpha))
        lp = solve_cmdp_lp(model, env.thresholds.double())
        free = solve_cmdp_lp(model, None)
        result.update(value=V, constraint=G, feasible=feasible, lp_value=lp.value, lp_status=lp.status,
                      lp_constraint=None if lp.constraint is None else lp.constraint.tolist(),
                      unconstrained_value=free.value,
                      optimality_gap=V - lp.value if lp.feasible else math.nan)
        sense = "max" if model.maximize else "min"
        print(f"  exact:        V = {_fmt(V)}   G = {_fmt(G)}   (alpha {_fmt(alpha)}, feasible: {_fmt(feasible)})")
        print(f"  LP optimum:   V* = {_fmt(lp.value)}   G* = {_fmt(result['lp_constraint'])}   ({lp.status}, {sense}imise)"
              f"   gap V - V* = {_fmt(result['optimality_gap'])}")
        print(f"  unconstrained optimum: V = {_fmt(free.value)}")
    if not finite or args.monte_carlo:
        if probs is not None and not finite:
            raise CLIError(f"{path} holds a 'probs' table, but {benchmark} has continuous states: save the policy "
                           "as {'actor': <TorchRL actor module>, 'config': {'benchmark': ...}} instead.")
        if probs is not None:
            actor = table_actor(probs.float())
        else:
            actor = policy["actor"]
            if not callable(actor):
                raise CLIError(f"'actor' in {path} is not callable (expected a TorchRL actor module).")
        steps = args.steps
        if steps is None:
            steps = env.horizon if not finite else max(1, min(1000, math.ceil(math.log(1e-6) / math.log(env.gamma))))
        mc_env = _make_env(benchmark, kwargs, batch_size=[args.episodes], horizon=max(steps, 1))
        if probs is not None and finite and tuple(probs.shape) != (env.num_states, env.num_actions):
            raise CLIError(f"'probs' has shape {tuple(probs.shape)}; {benchmark} needs [{env.num_states}, {env.num_actions}].")
        seed = 0 if args.seed is None else args.seed
        ret = rollout_returns(mc_env, actor, steps, seed=seed)
        n = args.episodes
        v, g = ret["value"].double(), ret["constraint"].double()
        sem = lambda x: float(x.std(0, unbiased=True) / math.sqrt(n)) if n > 1 else math.nan  # noqa: E731
        result["monte_carlo"] = {
            "episodes": n, "steps": steps, "seed": seed, "value": float(v.mean()), "value_sem": sem(v),
            "constraint": g.mean(0).tolist(), "constraint_sem": [sem(g[:, k]) for k in range(g.shape[1])],
        }
        mc = result["monte_carlo"]
        print(f"  Monte Carlo ({n} paths x {steps} steps, seed {seed}): V = {_fmt(mc['value'])} +- "
              f"{_fmt(mc['value_sem'], 2)}   G = {_fmt(mc['constraint'])} +- {_fmt(mc['constraint_sem'], 2)}"
              f"   (alpha {_fmt(alpha)})")
        if not finite:
            print("  LP optimum:   n/a (this benchmark has no finite model)")
    if args.json:
        print(json.dumps(result, indent=2, default=str))
    return result


# =============================================================================== solve
def cmd_solve(args) -> dict:
    import torch

    from safe_cce.solvers import solve_cmdp_lp

    _check_benchmark(args.benchmark, finite=True, what="solve (the exact LP)")
    kwargs = _env_args(args.env_arg)
    if args.gamma is not None:
        kwargs["gamma"] = args.gamma
    if args.alpha is not None:
        kwargs["alpha"] = args.alpha
    env = _make_env(args.benchmark, kwargs)
    model = env.model.to(dtype=torch.float64)
    start = time.perf_counter()
    lp = solve_cmdp_lp(model, env.thresholds.double())
    free = solve_cmdp_lp(model, None)
    as_list = lambda t: None if t is None else t.tolist()  # noqa: E731
    result = {
        "benchmark": args.benchmark, "config": env.config, "num_states": env.num_states,
        "num_actions": env.num_actions, "num_constraints": env.num_constraints, "gamma": env.gamma,
        "maximize": model.maximize, "thresholds": env.thresholds.tolist(),
        "constrained": {"status": lp.status, "value": lp.value, "constraint": as_list(lp.constraint)},
        "unconstrained": {"status": free.status, "value": free.value, "constraint": as_list(free.constraint)},
        "solve_seconds": time.perf_counter() - start,
    }
    c, u = result["constrained"], result["unconstrained"]
    print(f"{args.benchmark}: S={env.num_states} A={env.num_actions} K={env.num_constraints} gamma={env.gamma} "
          f"({'maximise' if model.maximize else 'minimise'} V), alpha = {_fmt(result['thresholds'])}")
    print(f"  constrained LP optimum:   V* = {_fmt(c['value'])}   G = {_fmt(c['constraint'])}   ({c['status']})")
    print(f"  unconstrained optimum:    V  = {_fmt(u['value'])}   G = {_fmt(u['constraint'])}")
    binds = lp.feasible and free.constraint is not None and any(
        g > a + 1e-9 for g, a in zip(free.constraint.tolist(), result["thresholds"]))
    result["constraint_binds"] = bool(binds)
    print(f"  the constraint {'binds' if binds else 'does not bind'} at alpha = {_fmt(result['thresholds'])}")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / f"optimum_{args.benchmark}.json").write_text(json.dumps(result, indent=2))
    if args.json:
        print(json.dumps(result, indent=2))
    return result


# =============================================================================== reproduce
_FINITE_QUICK = ["--iterations", "2", "--samples", "12", "--data-steps", "200", "--data-envs", "1", "--no-progress"]


def _first_row(path: Path) -> dict | None:
    try:
        with open(path) as f:
            return next(csv.DictReader(f))
    except (OSError, StopIteration):
        return None


def _run_line(s: dict, label: str = "") -> str:
    alpha = s.get("thresholds")
    frac = s.get("fraction_of_lp_optimum")
    frac_txt = f", {frac:.0%} of it" if isinstance(frac, float) and not math.isnan(frac) and frac >= 0 else ""
    return (f"{label}final V = {_fmt(s.get('final_exact_value'))}, G = {_fmt(s.get('final_exact_constraint'))} "
            f"(alpha {_fmt(alpha)}, feasible: {_fmt(s.get('final_feasible'))}); LP optimum V* = "
            f"{_fmt(s.get('lp_value'))}{frac_txt}; {s.get('iterations')} CE iterations")


def _start_line(metrics: Path, alpha: list) -> str:
    row = _first_row(metrics)
    if row is None:
        return ""
    g0 = float(row["exact_constraint_0"])
    return f"iteration 1: G = {_fmt(g0)} ({'feasible' if g0 <= alpha[0] + 1e-9 else 'infeasible'}); "


def _measure_chain_walk(summary: dict, out: Path) -> dict[str, str]:
    return {"Fig. 3": _start_line(out / "metrics.csv", summary["thresholds"]) + _run_line(summary)
            + f"; infeasible iterations after the first feasible one: "
              f"{summary.get('iterations_infeasible_after_first_feasible')}"}


def _measure_random_mdp_comparison(summary: dict, out: Path) -> dict[str, str]:
    parts = []
    for name, r in summary["methods"].items():
        samples = "model" if r.get("samples") is None else f"{r['samples']} samples"
        parts.append(f"{name}: V = {_fmt(r['exact_value'])}, G = {_fmt(r['exact_constraint'])} ({samples})")
    return {"Fig. 8": f"exact cost-to-go V and constraint G (alpha {_fmt(summary['alpha'])}; {summary['note']}) -- "
                      + "; ".join(parts)}


def _measure_threshold(summary: dict, out: Path) -> dict[str, str]:
    main_s = summary["main"]
    ev = main_s["config"]["evaluator"]
    res = {"Fig. 4": _start_line(out / ev / "metrics.csv", main_s["thresholds"]) + _run_line(main_s)}
    blocks = summary.get("visit_share_by_block", {})
    ql = summary.get("q_learning", {})
    parts = [f"{name}: {'/'.join(f'{x:.2f}' for x in shares)}" for name, shares in blocks.items()]
    res["Fig. 5"] = ("share of visits in states 0-99/100-199/200-299/300-399 -- " + "; ".join(parts)
                     + f"; Q-learning policy exact V = {_fmt(ql.get('exact_value'))}, G = {_fmt(ql.get('exact_constraint'))}")
    cmp = summary.get("compare")
    if cmp is not None:
        res["Fig. 7"] = (f"{ev.upper()}: V = {_fmt(main_s['final_exact_value'])}, G = {_fmt(main_s['final_exact_constraint'])}; "
                         f"{cmp['config']['evaluator'].upper()}: V = {_fmt(cmp['final_exact_value'])}, "
                         f"G = {_fmt(cmp['final_exact_constraint'])} (alpha {_fmt(main_s['thresholds'])}, "
                         f"LP V* = {_fmt(main_s['lp_value'])})")
    return res


def _measure_random_mdp(summary: dict, out: Path) -> dict[str, str]:
    parts = []
    lp = None
    for method, s in summary.items():
        lp = s.get("lp_value")
        parts.append(f"{method.upper()}: {_start_line(out / method / 'metrics.csv', s['thresholds'])}final V = "
                     f"{_fmt(s['final_exact_value'])}, G = {_fmt(s['final_exact_constraint'])} (feasible: "
                     f"{_fmt(s['final_feasible'])})")
    alpha = next(iter(summary.values()))["thresholds"] if summary else None
    return {"Fig. 6": "; ".join(parts) + f"; alpha {_fmt(alpha)}, LP optimum V* = {_fmt(lp)} (cost-to-go, minimised)"}


def _measure_optima(summary: dict, out: Path) -> dict[str, str]:
    parts = [f"{name}: V* = {_fmt(r['constrained']['value'])} (unconstrained {_fmt(r['unconstrained']['value'])}, "
             f"alpha {_fmt(r['thresholds'])})" for name, r in summary.items()]
    return {"Optima": "; ".join(parts)}


def _measure_vehicle(summary: dict, out: Path) -> dict[str, str]:
    parts = []
    for name, r in summary["monte_carlo"].items():
        used = summary.get("samples_used", {}).get(name)
        feas = summary.get("feasible", {}).get(name)
        parts.append(f"{name}: V = {_fmt(r['value_mean'])} +- {_fmt(r['value_se'], 2)}, G = "
                     f"{_fmt(r['constraint_mean'])} +- {_fmt(r['constraint_se'], 2)}"
                     + (f" (feasible: {_fmt(feas)})" if feas is not None else "")
                     + (f", {used} samples" if used is not None else ""))
    first = next(iter(summary["monte_carlo"].values()))
    return {"Fig. 9": f"Monte Carlo from the start state ({first.get('runs')} runs x {first.get('steps')} steps, "
                      f"alpha {_fmt(summary.get('thresholds'))}): " + "; ".join(parts)}


def _flatten(obj: Any, prefix: str = "") -> list[tuple[str, Any]]:
    if isinstance(obj, dict):
        items = []
        for k, v in obj.items():
            if k in ("config", "env", "policy"):
                continue
            items += _flatten(v, f"{prefix}{k}.")
        return items
    if isinstance(obj, (int, float, bool)) or (isinstance(obj, list) and len(obj) <= 4
                                               and all(isinstance(x, (int, float)) for x in obj)):
        return [(prefix[:-1], obj)]
    return []


def _measure_generic(summary: Any, out: Path, figures: Sequence[str]) -> dict[str, str]:
    words = ("value", "constraint", "feasible", "cost", "return", "alpha", "threshold")
    leaves = [(k, v) for k, v in _flatten(summary) if any(w in k.lower() for w in words)][:14]
    text = "; ".join(f"{k} = {_fmt(v)}" for k, v in leaves) or "(no numbers found in its summary)"
    return {fig: text for fig in figures}


@dataclass(frozen=True)
class Recipe:
    name: str  # module recipes.<name> and subfolder
    figures: tuple[str, ...]
    title: str
    claims: dict  # figure -> the paper's claim
    quick: tuple[str, ...] | None  # quick argv when the module defines no QUICK_ARGS
    measure: Callable[..., dict] | None
    images: tuple[str, ...] = ()
    summary_file: str = "summary.json"


RECIPES: list[Recipe] = [
    Recipe("solve_benchmarks", ("Optima",), "Exact LP optima of the finite benchmarks",
           {"Optima": "(not in the paper) the exact constrained optimum that each learner should approach"},
           (), _measure_optima, (), "optima.json"),
    Recipe("chain_walk", ("Fig. 3",), "Chain walk, Off-Pol-CCE with ETD",
           {"Fig. 3": "alpha = 8: the initial policy is not safe; the agent quickly moves to safe policies and later "
                      "finds safe policies with a higher objective value."},
           tuple(_FINITE_QUICK), _measure_chain_walk, ("fig3_value_constraint.png",)),
    Recipe("threshold_mdp", ("Fig. 4", "Fig. 5", "Fig. 7"), "Threshold MDP: CCE with ETD, visits vs Q-learning, ETD vs PTD",
           {"Fig. 4": "alpha = 0, ETD, 50 CE iterations: the initial policy is safe with a low constraint value; G rises "
                      "as V improves; the policy after 50 updates is safe with a high objective value.",
            "Fig. 5": "over 4000 steps Q-learning (unconstrained) stays mostly in states 0-99 (high reward); Off-Pol-CCE "
                      "stays in states 100-199 (low cost). [The exact optimum, V = 50 at G = 0, mixes states 0-99 "
                      "and 300-399; the paper's policy gets V = 37.]",
            "Fig. 7": "the ETD vs PTD comparison of Fig. 6, repeated on the threshold MDP (the text says no more "
                      "than that)."},
           tuple(_FINITE_QUICK + ["--visit-steps", "100"]), _measure_threshold,
           ("fig4_value_constraint.png", "fig5_state_visits.png", "fig7_etd_vs_ptd.png")),
    Recipe("random_mdp", ("Fig. 6",), "Random MDP: ETD vs PTD inside Off-Pol-CCE",
           {"Fig. 6": "alpha = 0, 100 CE iterations, start state 0, cost-to-go minimised: with ETD a steady improvement "
                      "from a feasible initial policy; with PTD no significant change of the constraint value."},
           tuple(_FINITE_QUICK), _measure_random_mdp, ("fig6_etd_vs_ptd.png",)),
    Recipe("random_mdp_comparison", ("Fig. 8",), "Random MDP: CAC vs Off-Pol-CCE vs value iteration",
           {"Fig. 8": "cost-to-go over 100 steps, 50 paths: CAC and Off-Pol-CCE are comparable (value iteration, MDPT, "
                      "is optimal); their G (alpha = 100) lies midway between MDPT_MinConstr and MDPT_MaxConstr."},
           tuple(_FINITE_QUICK), _measure_random_mdp_comparison, ()),
    Recipe("vehicle", ("Fig. 9",), "Straight-path vehicle: CAC vs Off-Pol-CCE",
           {"Fig. 9": "alpha = 1, gamma = 0.9, 10 Monte Carlo runs of 400 steps, 1e6 learning iterations each: "
                      "Off-Pol-CCE learns better safe policies than CAC (higher V and lower G)."},
           ("--iterations", "1", "--samples", "12", "--data-steps", "20", "--data-envs", "4", "--cac-steps", "64",
            "--cac-steps-per-iteration", "32", "--mc-runs", "2", "--eval-steps", "20", "--plot-steps", "10",
            "--no-progress"), _measure_vehicle, ("fig9_value_constraint.png", "fig9_trajectories.png")),
]


def _run_recipe(recipe: Recipe, sub: Path, quick: bool) -> tuple[str, Any, str]:
    """Run one recipe; returns (status, summary, detail)."""
    module_name = f"recipes.{recipe.name}"
    try:
        found = importlib.util.find_spec(module_name) is not None
    except (ImportError, ValueError):
        found = False
    if not found:
        return "missing", None, f"module {module_name} does not exist yet"
    try:
        module = importlib.import_module(module_name)
    except Exception as err:  # noqa: BLE001 - a broken recipe must not stop the others
        return "failed", None, f"import error: {type(err).__name__}: {err}"
    if not hasattr(module, "main"):
        return "failed", None, f"{module_name} has no main(argv)"
    argv = ["--out", str(sub)]
    if quick:
        argv += list(getattr(module, "QUICK_ARGS", recipe.quick or ()))
    try:
        summary = module.main(argv)
    except SystemExit as err:
        if err.code == 130:
            raise KeyboardInterrupt from err
        if err.code in (0, None):
            summary = None
        else:
            return "failed", None, f"exited with status {err.code} (argv {argv})"
    except KeyboardInterrupt:
        raise
    except Exception as err:  # noqa: BLE001
        last = traceback.format_exception_only(type(err), err)[-1].strip()
        return "failed", None, last
    if not isinstance(summary, dict):
        path = sub / recipe.summary_file
        summary = json.loads(path.read_text()) if path.is_file() else None
    return "ok", summary, ""


def _md_cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def cmd_reproduce(args) -> dict:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = [r.name for r in RECIPES]
    only = args.only or names
    unknown = [n for n in only if n not in names]
    if unknown:
        raise CLIError(f"--only: unknown recipe(s) {unknown}; choose from {names}.")
    results = []
    start_all = time.perf_counter()
    try:
        for recipe in RECIPES:
            if recipe.name not in only:
                continue
            sub = out / recipe.name
            print(f"[reproduce] {recipe.name} ({', '.join(recipe.figures)}) -> {sub}", flush=True)
            start = time.perf_counter()
            status, summary, detail = _run_recipe(recipe, sub, args.quick)
            seconds = time.perf_counter() - start
            measured: dict[str, str] = {}
            if status == "ok":
                try:
                    if recipe.measure is not None and summary is not None:
                        measured = recipe.measure(summary, sub)
                    else:
                        measured = _measure_generic(summary or {}, sub, recipe.figures)
                except Exception as err:  # noqa: BLE001 - a summary of another shape: fall back
                    measured = _measure_generic(summary or {}, sub, recipe.figures)
                    detail = f"summary not in the expected shape ({type(err).__name__}: {err})"
            results.append({"recipe": recipe, "status": status, "detail": detail, "seconds": seconds,
                            "measured": measured})
            print(f"[reproduce] {recipe.name}: {status}{' - ' + detail if detail else ''} ({seconds:.1f} s)", flush=True)
            _write_report(out, results, quick=args.quick, seconds=time.perf_counter() - start_all)  # so far
    finally:
        report = _write_report(out, results, quick=args.quick, seconds=time.perf_counter() - start_all)
    print(f"[reproduce] report: {report}")
    brief = {r["recipe"].name: {"status": r["status"], "detail": r["detail"], "seconds": r["seconds"],
                                "measured": r["measured"]} for r in results}
    (out / "reproduce.json").write_text(json.dumps({"quick": args.quick, "recipes": brief}, indent=2))
    return {"report": str(report), "recipes": brief}


def _write_report(out: Path, results: list[dict], *, quick: bool, seconds: float) -> Path:
    lines = ["# safe_cce: the paper's figures, reproduced", ""]
    lines.append(f"Written by `safe-cce reproduce{' --quick' if quick else ''}` on {time.strftime('%Y-%m-%d %H:%M')} "
                 f"in {seconds:.0f} s. Each figure's recipe ran into its subfolder (`<recipe>/`), which holds its "
                 "metrics.csv, summary.json, final_policy.pt and figures.")
    if quick:
        lines += ["", "> **Quick settings** (a few CE iterations on tiny datasets): a smoke test of the pipeline. "
                      "These numbers are *not* comparable with the paper's; run without `--quick` for that."]
    lines += ["", "| Figure | Paper's claim | Our measurement | Status |", "|---|---|---|---|"]
    for r in results:
        rec = r["recipe"]
        status = r["status"] + (f": {r['detail']}" if r["detail"] else "") + f" ({r['seconds']:.0f} s)"
        for fig in rec.figures:
            lines.append(f"| {fig} | {_md_cell(rec.claims.get(fig, ''))} | {_md_cell(r['measured'].get(fig, '-'))} | "
                         f"{_md_cell(status)} |")
    for r in results:
        rec = r["recipe"]
        lines += ["", f"## {', '.join(rec.figures)}: {rec.title}", "",
                  f"Recipe `python -m recipes.{rec.name}`, outputs in `{rec.name}/`. Status: **{r['status']}**"
                  + (f" ({r['detail']})" if r["detail"] else "") + "."]
        for fig in rec.figures:
            lines += ["", f"- **{fig}, paper:** {rec.claims.get(fig, '')}",
                      f"- **{fig}, measured:** {r['measured'].get(fig, '-')}"]
        images = list(rec.images) or sorted(p.name for p in (out / rec.name).glob("*.png"))
        for img in images:
            if (out / rec.name / img).is_file():
                lines += ["", f"![{img}]({rec.name}/{img})"]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


# =============================================================================== parser
_EPILOG = """\
examples:
  safe-cce solve threshold_mdp
  safe-cce collect threshold_mdp --steps 20000 --seed 0 --out data/threshold
  safe-cce train cce threshold_mdp --dataset data/threshold --out runs/thr --iterations 50
  safe-cce train cce threshold_mdp --out runs/thr --iterations 80 --resume   # continue a run
  safe-cce train cac random_mdp --out runs/cac --iterations 100
  safe-cce evaluate runs/thr/final_policy.pt --monte-carlo
  safe-cce reproduce --out runs/paper [--quick]

benchmarks: chain_walk, random_mdp, threshold_mdp (finite, exact model), vehicle (continuous state).
"""


def _add_env_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env-arg", action="append", metavar="KEY=VALUE", default=None,
                   help="benchmark constructor argument (repeatable; VALUE is read as JSON, else as a string), "
                        "e.g. --env-arg num_states=100 --env-arg initial_state=null")


def _add_train_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("benchmark", metavar="BENCHMARK", help="chain_walk, random_mdp or threshold_mdp")
    p.add_argument("--out", required=True, type=Path, help="output folder of the run")
    p.add_argument("--config", default=None, metavar="JSON",
                   help="settings from a JSON file (a summary.json's config, or a dict of fields); flags override it")
    p.add_argument("--iterations", type=int, default=None, help="training iterations (may grow on --resume)")
    p.add_argument("--seed", type=int, default=None, help="seed of data collection and of the trainer")
    p.add_argument("--gamma", type=float, default=None, help="discount (default: the benchmark's)")
    p.add_argument("--alpha", type=float, nargs="+", default=None, help="constraint thresholds, one per constraint")
    _add_env_arg(p)
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="safe-cce", description="Offline safe RL with the off-policy constrained cross-entropy method "
        "(Off-Pol-CCE): collect behaviour data, train, evaluate, solve and reproduce the paper's figures.",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--traceback", action="store_true", help="show the Python traceback of an error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("collect", help="collect a behaviour dataset (a TorchRL replay buffer on disk)",
                       description="Run a behaviour policy in a benchmark and save every transition, with "
                       "mu(a|s), as a dataset folder (BehaviourDataset.save).")
    p.add_argument("benchmark", metavar="BENCHMARK", help="one of " + ", ".join(BENCHMARK_NAMES))
    p.add_argument("--steps", type=int, required=True, help="steps per env copy T")
    p.add_argument("--envs", type=int, default=1, help="parallel env copies B (B * T transitions; default: 1)")
    p.add_argument("--behaviour", choices=("uniform", "lp-mixture"), default="uniform",
                   help="behaviour policy: uniform, or the LP optimum mixed 50/50 with uniform (default: uniform)")
    p.add_argument("--seed", type=int, default=0, help="seed of the env and the action draws (default: 0)")
    p.add_argument("--horizon", type=int, default=None,
                   help="steps before a copy resets (default: --steps for finite benchmarks, else the benchmark's)")
    p.add_argument("--out", required=True, type=Path, help="dataset folder")
    p.add_argument("--force", action="store_true", help="overwrite a dataset already in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_env_arg(p)

    p = sub.add_parser("train", help="train Off-Pol-CCE (offline) or constrained actor-critic (online)",
                       description="Train on a finite benchmark; checkpointed every iteration (--resume continues "
                       "exactly). Defaults are those of the benchmark's figure recipe (recipes/<benchmark>.py).")
    algos = p.add_subparsers(dest="algorithm", metavar="ALGORITHM", required=True)
    c = algos.add_parser("cce", help="Off-Pol-CCE from a behaviour dataset (run_finite_cce)",
                         description="Off-Pol-CCE: constrained CEM over softmax policies, every sample evaluated "
                         "off-policy (ETD/PTD) from one behaviour dataset. Writes metrics.csv, summary.json, "
                         "final_policy.pt, checkpoint.pt and dataset/ into --out.")
    _add_train_common(c)
    c.add_argument("--dataset", default=None, help="a dataset folder (safe-cce collect); default: collect one into OUT/dataset")
    c.add_argument("--samples", type=int, default=None, help="policy samples per CE iteration n_j")
    c.add_argument("--elite-fraction", type=float, default=None, help="rho")
    c.add_argument("--evaluator", choices=EVALUATORS, default=None,
                   help="off-policy evaluator (default: tabular, certainty equivalence from the data's counts); "
                        "exact: the model-based oracle, for ablations")
    c.add_argument("--lam", type=float, default=None, help="ETD lambda")
    c.add_argument("--pt", type=float, default=None, help="PTD perturbation")
    c.add_argument("--ridge", type=float, default=None, help="ridge term of the closed-form solves")
    c.add_argument("--data-steps", type=int, default=None, help="behaviour steps per env copy (when collecting)")
    c.add_argument("--data-envs", type=int, default=None, help="behaviour env copies (when collecting)")
    c.add_argument("--data-horizon", type=int, default=None, help="behaviour trajectory length (default: --data-steps)")
    c.add_argument("--behaviour", choices=("uniform", "lp-mixture"), default=None, help="behaviour policy (when collecting)")
    c.add_argument("--policy-features", choices=("onehot", "chebyshev"), default=None, help="policy features")
    c.add_argument("--order", type=int, default=None, help="Chebyshev order")
    c.add_argument("--temperature", type=float, default=None, help="softmax temperature tau")
    c.add_argument("--covariance", choices=("identity", "diagonal"), default=None, help="search covariance")
    c.add_argument("--init-std", type=float, default=None, help="initial search std")
    c.add_argument("--min-std", type=float, default=None, help="search std floor")
    c.add_argument("--smoothing", type=float, default=None, help="mean smoothing in (0, 1]; 1: move to the elite mean")
    c.add_argument("--std-smoothing", type=float, default=None, help="smoothing of the diagonal std refit in (0, 1]")
    c.add_argument("--weighting", choices=("uniform", "value", "rank"), default=None, help="elite weights")
    c.add_argument("--infeasible-rank", choices=("objective", "violation"), default=None,
                   help="how infeasible samples fill the elite set")
    c.add_argument("--margin", type=float, default=None, help="learn against alpha - margin")
    c.add_argument("--confidence", type=float, default=None,
                   help="test feasibility on the upper bound G + z std at this one-sided level in [0.5, 1) "
                        "(tabular evaluator; default: off)")
    c.add_argument("--bootstrap", type=int, default=None,
                   help="bootstrap replicates of the final estimate's sampling error (default: 20; 0: off)")
    c.add_argument("--device", default=None, help="torch device of the evaluator (cpu, cuda)")
    a = algos.add_parser("cac", help="constrained actor-critic with SPSA (online, the paper's baseline)",
                         description="Constrained actor-critic (Bhatnagar 2010 reconstruction) on the simulator; "
                         "writes the same files as `train cce`.")
    _add_train_common(a)
    a.add_argument("--steps-per-iteration", type=int, default=None, help="env steps per iteration (default: 1000)")
    a.add_argument("--replicas", type=int, default=None, help="independent replicas R (default: 1)")
    a.add_argument("--actor-every", type=int, default=None, help="env steps between actor moves (default: 100)")
    a.add_argument("--perturbation", type=float, default=None, help="SPSA perturbation delta (default: 1.5)")
    a.add_argument("--theta-max", type=float, default=None, help="theta box half-width (default: 3)")
    a.add_argument("--lambda-max", type=float, default=None, help="multiplier cap (default: 100)")
    a.set_defaults(dataset=None)

    p = sub.add_parser("evaluate", help="evaluate a saved policy (exact on finite benchmarks, else Monte Carlo)",
                       description="Evaluate a policy file: final_policy.pt (a dict with a [S, A] 'probs' table and "
                       "its training config), a bare [S, A] tensor, or a dict with an 'actor' module. Prints V, G "
                       "and the LP optimum; Monte Carlo returns with --monte-carlo or on the vehicle.")
    p.add_argument("policy", metavar="POLICY.pt", help="policy file")
    p.add_argument("--benchmark", default=None, help="benchmark (default: the one the policy was trained on)")
    _add_env_arg(p)
    p.add_argument("--monte-carlo", action="store_true", help="also estimate V and G by batched rollouts")
    p.add_argument("--episodes", type=int, default=10, help="Monte Carlo paths (default: 10)")
    p.add_argument("--steps", type=int, default=None, help="steps per path (default: horizon / until gamma^t < 1e-6)")
    p.add_argument("--seed", type=int, default=None, help="Monte Carlo seed (default: 0, or the vehicle recipe's seed)")
    p.add_argument("--json", action="store_true", help="also print the result as JSON")

    p = sub.add_parser("solve", help="the exact constrained (LP) and unconstrained optima of a finite benchmark",
                       description="Solve Altman's occupation-measure LP at the benchmark's thresholds, and the "
                       "unconstrained problem.")
    p.add_argument("benchmark", metavar="BENCHMARK", help="chain_walk, random_mdp or threshold_mdp")
    p.add_argument("--gamma", type=float, default=None, help="discount (default: the benchmark's)")
    p.add_argument("--alpha", type=float, nargs="+", default=None, help="constraint thresholds")
    _add_env_arg(p)
    p.add_argument("--out", type=Path, default=None, help="also write optimum_<benchmark>.json into this folder")
    p.add_argument("--json", action="store_true", help="also print the result as JSON")

    p = sub.add_parser("reproduce", help="run every figure recipe and write report.md",
                       description="Run each figure recipe into OUT/<recipe>/ and write OUT/report.md with each "
                       "figure beside the paper's claim and our measured numbers. A recipe that is missing or "
                       "fails is reported as such; the others still run.")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--quick", action="store_true", help="tiny settings (a smoke test, minutes -> seconds)")
    p.add_argument("--only", nargs="+", default=None, metavar="RECIPE",
                   help="run only these recipes: " + ", ".join(r.name for r in RECIPES))
    return parser


_COMMANDS = {"collect": cmd_collect, "train": cmd_train, "evaluate": cmd_evaluate, "solve": cmd_solve,
             "reproduce": cmd_reproduce}


def run(argv: Sequence[str] | None = None) -> Any:
    """Parse ``argv`` and run the command; returns its result (a dict) and raises on errors."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from safe_cce import __version__

        print(f"safe-cce {__version__}")
        return {"version": __version__}
    if args.command is None:
        parser.print_help()
        return None
    if args.threads is not None:
        import torch

        torch.set_num_threads(max(1, args.threads))
    return _COMMANDS[args.command](args)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``safe-cce``; returns the exit status (0 ok, 1 error, 2 usage, 130 interrupted)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    show_tb = "--traceback" in argv
    try:
        run(argv)
    except SystemExit as err:  # argparse usage errors and --help
        return err.code if isinstance(err.code, int) else (0 if err.code is None else 1)
    except KeyboardInterrupt:
        print("\nsafe-cce: interrupted; a training run resumes from its last finished iteration with --resume",
              file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001
        from safe_cce.checkpoint import CheckpointError

        user_errors = (CLIError, ValueError, FileNotFoundError, FileExistsError, CheckpointError, TypeError)
        if show_tb or not isinstance(err, user_errors):
            raise
        msg = str(err) if not isinstance(err, FileNotFoundError) or err.filename is None else \
            f"{err.strerror}: {err.filename}"
        print(f"safe-cce: error: {msg}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
