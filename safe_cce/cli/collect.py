"""``safe-cce collect``: a behaviour dataset (a TorchRL replay buffer on disk)."""
from __future__ import annotations

import time
from pathlib import Path

from safe_cce.cli.common import (BENCHMARK_NAMES, FINITE_NAMES, CLIError, add_env_arg, check_benchmark, env_args,
                                 is_model_file, make_env)

HELP = "collect a behaviour dataset (a TorchRL replay buffer on disk)"


def add_parser(sub) -> None:
    p = sub.add_parser("collect", help=HELP, description="Run a behaviour policy in a benchmark and save every "
                       "transition, with mu(a|s), as a dataset folder (BehaviourDataset.save).")
    p.add_argument("benchmark", metavar="BENCHMARK", help="one of " + ", ".join(BENCHMARK_NAMES) + ", or a model "
                   "file FILE.npz / FILE.pt of your own CMDP")
    p.add_argument("--steps", type=int, required=True, help="steps per env copy T")
    p.add_argument("--envs", type=int, default=1, help="parallel env copies B (B * T transitions; default: 1)")
    p.add_argument("--behaviour", choices=("uniform", "lp-mixture", "benchmark"), default="uniform",
                   help="behaviour policy: uniform, the LP optimum mixed 50/50 with uniform, or the benchmark's own "
                        "(scarce_cmdp) (default: uniform)")
    p.add_argument("--seed", type=int, default=0, help="seed of the env and the action draws (default: 0)")
    p.add_argument("--horizon", type=int, default=None,
                   help="steps before a copy resets (default: --steps for finite benchmarks, else the benchmark's)")
    p.add_argument("--out", required=True, type=Path, help="dataset folder")
    p.add_argument("--force", action="store_true", help="overwrite a dataset already in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_env_arg(p)
    p.set_defaults(handler=run, validate=validate)


def _collect_model_file(args, kwargs: dict):
    """``collect FILE.npz``: the dataset ``train cce FILE.npz`` would collect with these settings."""
    from safe_cce.data.dataset import collect
    from safe_cce.data.torchrl_dataset import make_behaviour

    ref = make_env(args.benchmark, kwargs)
    env = make_env(args.benchmark, kwargs, batch_size=[args.envs], horizon=args.horizon or args.steps)
    return collect(env, make_behaviour(args.behaviour, ref), args.steps, seed=args.seed, progress=not args.no_progress,
                   metadata={"benchmark": Path(args.benchmark).stem, "behaviour_name": args.behaviour})


def validate(args) -> None:
    """The torch-free checks, before anything is imported."""
    check_benchmark(args.benchmark)


def run(args) -> dict:
    check_benchmark(args.benchmark)  # before torch is imported
    model_file = is_model_file(args.benchmark)
    from safe_cce.data.dataset import METADATA_FILE
    from safe_cce.data.torchrl_dataset import collect_benchmark
    from safe_cce.pipelines.checks import check_env_kwargs, check_model_memory, check_transition_memory

    kwargs = env_args(args.env_arg)
    if not model_file:
        check_env_kwargs(args.benchmark, kwargs)
        check_model_memory(args.benchmark, kwargs)
    check_transition_memory(args.steps * args.envs)
    if args.behaviour == "lp-mixture" and args.benchmark not in FINITE_NAMES and not model_file:
        raise CLIError(f"--behaviour lp-mixture needs a finite benchmark with an exact model; {args.benchmark} has "
                       "none: use --behaviour uniform.")
    out = Path(args.out)
    if (out / METADATA_FILE).is_file() and not args.force:
        raise CLIError(f"{out} already holds a dataset; pass --force to overwrite it or choose another --out.")
    start = time.perf_counter()
    if model_file:
        dataset = _collect_model_file(args, kwargs)
    else:
        dataset = collect_benchmark(args.benchmark, steps=args.steps, envs=args.envs, behaviour=args.behaviour,
                                    seed=args.seed, horizon=args.horizon, env_kwargs=kwargs,
                                    progress=not args.no_progress)
    if args.force:  # only once the new data are in hand: a failed collection keeps the old dataset
        import shutil

        for stale in (out / METADATA_FILE, out / "buffer"):
            if stale.is_dir():
                shutil.rmtree(stale)
            elif stale.exists():
                stale.unlink()
    dataset.save(out)
    result = {"path": str(out), "benchmark": args.benchmark, "transitions": len(dataset),
              "envs": args.envs, "steps": args.steps, "behaviour": args.behaviour, "seed": args.seed,
              "seconds": time.perf_counter() - start}
    print(f"collected {len(dataset)} transitions on {args.benchmark} ({args.envs} x {args.steps} steps, "
          f"{args.behaviour} behaviour, seed {args.seed}) in {result['seconds']:.1f} s -> {out}")
    if args.benchmark in FINITE_NAMES or model_file:
        print(f"train on it with: safe-cce train cce {args.benchmark} --dataset {out} --out "
              f"runs/{Path(args.benchmark).stem}")
    return result
