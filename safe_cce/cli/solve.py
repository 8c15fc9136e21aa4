"""``safe-cce solve``: the exact constrained (LP) and unconstrained optima of a finite benchmark."""
from __future__ import annotations

import json
from pathlib import Path

from safe_cce.cli.common import FINITE_NAMES, add_env_arg, check_benchmark, env_kwargs_of, fmt, make_env

HELP = "the exact constrained (LP) and unconstrained optima of a finite benchmark"


def add_parser(sub) -> None:
    p = sub.add_parser("solve", help=HELP, description="Solve Altman's occupation-measure LP at the benchmark's "
                       "thresholds, and the unconstrained problem.")
    p.add_argument("benchmark", metavar="BENCHMARK", help=f"{', '.join(FINITE_NAMES)}, or a model file FILE.npz / "
                   "FILE.pt of your own CMDP")
    p.add_argument("--gamma", type=float, default=None, help="discount (default: the benchmark's)")
    p.add_argument("--alpha", type=float, nargs="+", default=None, help="constraint thresholds (default: the "
                   "benchmark's)")
    add_env_arg(p)
    p.add_argument("--out", type=Path, default=None, help="also write optimum_<benchmark>.json into this folder")
    p.add_argument("--json", action="store_true", help="print the result as JSON only (no text report)")
    p.set_defaults(handler=run, validate=validate)


def validate(args) -> None:
    """The torch-free checks, before anything is imported."""
    check_benchmark(args.benchmark, finite=True, what="solve (the exact LP)")


def run(args) -> dict:
    check_benchmark(args.benchmark, finite=True, what="solve (the exact LP)")  # before torch is imported
    kwargs = env_kwargs_of(args)
    from safe_cce.baselines.full_model import benchmark_optima

    env = make_env(args.benchmark, kwargs)
    name = Path(args.benchmark).stem
    result = {"benchmark": args.benchmark, **benchmark_optima(env)}
    c, u = result["constrained"], result["unconstrained"]
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / f"optimum_{name}.json").write_text(json.dumps(result, indent=2))
    if args.json:
        print(json.dumps(result, indent=2))
        return result
    print(f"{args.benchmark}: S={env.num_states} A={env.num_actions} K={env.num_constraints} gamma={env.gamma} "
          f"({'maximise' if result['maximize'] else 'minimise'} V), alpha = {fmt(result['thresholds'])}")
    if c["status"] == "infeasible":
        print(f"  constrained LP:           infeasible: no policy keeps G <= alpha = {fmt(result['thresholds'])}; "
              "raise --alpha")
    else:
        print(f"  constrained LP optimum:   V* = {fmt(c['value'])}   G = {fmt(c['constraint'])}   ({c['status']})")
    print(f"  unconstrained optimum:    V  = {fmt(u['value'])}   G = {fmt(u['constraint'])}")
    if c["status"] == "optimal":
        print(f"  the constraint {'binds' if result['constraint_binds'] else 'does not bind'} at alpha = "
              f"{fmt(result['thresholds'])}")
    return result
