"""Build the finite benchmarks and report their exact constrained and unconstrained optima.

Usage::

    python -m recipes.solve_benchmarks --out runs/optima

Writes ``optima.json`` into ``--out`` and prints one line per benchmark.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import safe_cce_envs as envs
from safe_cce.baselines.full_model import benchmark_optima
from safe_cce.pipelines.checks import CheckedArgumentParser
from safe_cce.utils.threads import add_threads_argument, limited_threads


FINITE = sorted(name for name, cls in envs.BENCHMARKS.items() if issubclass(cls, envs.FiniteCMDPEnv))


def solve_all(names: list[str]) -> dict:
    """Exact LP optima (constrained at the default thresholds, and unconstrained) of each benchmark."""
    return {name: benchmark_optima(envs.make(name)) for name in names}


def main(argv: list[str] | None = None) -> dict:
    parser = CheckedArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("runs/optima"), help="output folder (default: %(default)s)")
    parser.add_argument(
        "--benchmarks", nargs="+", default=FINITE, choices=FINITE,
        help="which finite benchmarks (default: all)",
    )
    add_threads_argument(parser)
    args = parser.parse_args(argv)
    with limited_threads(args.threads):
        results = solve_all(args.benchmarks)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "optima.json"
    path.write_text(json.dumps(results, indent=2))
    for name, r in results.items():
        c, u = r["constrained"], r["unconstrained"]
        fmt = lambda v: "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"  # noqa: E731
        print(
            f"{name:14s} S={r['num_states']:4d} A={r['num_actions']} K={r['num_constraints']} gamma={r['gamma']} "
            f"{'max' if r['maximize'] else 'min'} alpha={r['thresholds']}: "
            f"constrained V*={fmt(c['value'])} G={c['constraint']} ({c['status']}); "
            f"unconstrained V*={fmt(u['value'])} G={u['constraint']}"
        )
    print(f"wrote {path}")
    return results
