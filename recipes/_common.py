"""Shared command-line plumbing of the finite-benchmark recipes."""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from safe_cce.experiment import EVALUATORS, FiniteCCEConfig, describe_final_estimate, has_standard_error, run_finite_cce
from safe_cce.plotting import value_constraint_panels as curves_panels  # noqa: F401 (Figs. 3/4/6/7; train cce)
from safe_cce.settings import CheckedArgumentParser
from safe_cce.threads import add_threads_argument, limited_threads


def finite_parser(doc: str, *, out: str, defaults: dict) -> argparse.ArgumentParser:
    """The common flags; ``defaults`` overrides FiniteCCEConfig's and the env's defaults."""
    base = FiniteCCEConfig()
    d = {**base.to_dict(), **defaults}
    p = CheckedArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path(out), help="output folder (default: %(default)s)")
    p.add_argument("--seed", type=int, default=d["seed"], help="seed of data collection and CEM (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=d["iterations"], help="CE iterations (default: %(default)s)")
    p.add_argument("--samples", type=int, default=d["samples"], help="policy samples per iteration n_j (default: %(default)s)")
    p.add_argument("--elite-fraction", type=float, default=d["elite_fraction"], help="rho (default: %(default)s)")
    p.add_argument("--gamma", type=float, default=d.get("gamma"), help="discount (default: the benchmark's)")
    p.add_argument("--alpha", type=float, nargs="+", default=d.get("alpha"),
                   help="constraint thresholds, one per constraint (default: %(default)s)")
    p.add_argument("--evaluator", choices=EVALUATORS, default=d["evaluator"],
                   help="off-policy evaluator inside CCE; 'exact' is the model-based oracle for ablations "
                        "(default: %(default)s)")
    p.add_argument("--data-steps", type=int, default=d["data_steps"], help="behaviour transitions per trajectory (default: %(default)s)")
    p.add_argument("--data-envs", type=int, default=d["data_envs"], help="behaviour trajectories (default: %(default)s)")
    p.add_argument("--dataset", type=str, default=None, help="reuse a saved behaviour dataset (a folder)")
    p.add_argument("--covariance", choices=["identity", "diagonal"], default=d["covariance"],
                   help="search covariance: the paper's identity or a refit diagonal (default: %(default)s)")
    p.add_argument("--smoothing", type=float, default=d["smoothing"],
                   help="smoothing of the mean update in (0, 1]; 1 moves to the elite mean (default: %(default)s)")
    p.add_argument("--std-smoothing", type=float, default=d["std_smoothing"],
                   help="smoothing of the diagonal std refit; lower shrinks slower (default: %(default)s)")
    p.add_argument("--weighting", choices=["uniform", "value", "rank"], default=d["weighting"],
                   help="elite weights of the mean update (default: %(default)s)")
    p.add_argument("--infeasible-rank", choices=["objective", "violation"], default=d["infeasible_rank"],
                   help="how infeasible samples fill the elite set (default: %(default)s, the paper's)")
    p.add_argument("--margin", type=float, default=d.get("margin", 0.0),
                   help="learn against alpha - margin, a safety margin for estimation error (default: %(default)s)")
    p.add_argument("--confidence", type=float, default=None,
                   help="select against the upper bound G + z std at this one-sided level in [0.5, 1) (the tabular "
                        "evaluator's delta-method std; 0.5 tests the estimate itself). Default: "
                        f"{d.get('confidence')} with --evaluator tabular; the other evaluators have no std (use --margin)")
    p.set_defaults(recipe_confidence=d.get("confidence"))
    p.add_argument("--bootstrap", type=int, default=d["bootstrap"],
                   help="trajectory-bootstrap replicates of the final estimate's std, to compare with --margin "
                        "(default: %(default)s; 0: off)")
    p.add_argument("--device", default="cpu", help="torch device of the evaluator (default: %(default)s)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_threads_argument(p)
    return p


def script(main) -> None:
    """Run a recipe's ``main`` as a script: a user error is one line on stderr and exit status 1.

    Bad flags are usage errors already (the checked parser); this covers what the library refuses
    later (e.g. ``--alpha`` of the wrong length, an env argument out of range, a used ``--out``).
    """
    from safe_cce.checkpoint import CheckpointError

    try:
        main(sys.argv[1:])
    except (ValueError, TypeError, FileExistsError, FileNotFoundError, CheckpointError) as err:
        print(f"{Path(sys.argv[0]).stem}: error: {err}", file=sys.stderr)
        raise SystemExit(1) from None


def config_from_args(args, benchmark: str, env_kwargs: dict, **overrides) -> FiniteCCEConfig:
    env_kwargs = dict(env_kwargs)
    if args.gamma is not None:
        env_kwargs["gamma"] = args.gamma
    if args.alpha is not None:
        env_kwargs["alpha"] = args.alpha
    fields = dict(
        benchmark=benchmark, env_kwargs=env_kwargs, seed=args.seed, iterations=args.iterations,
        samples=args.samples, elite_fraction=args.elite_fraction, evaluator=args.evaluator,
        data_steps=args.data_steps, data_envs=args.data_envs, dataset=args.dataset,
        covariance=args.covariance, smoothing=args.smoothing, std_smoothing=args.std_smoothing,
        weighting=args.weighting, infeasible_rank=args.infeasible_rank,
        margin=args.margin, device=args.device, bootstrap=args.bootstrap,
        confidence=args.confidence if args.confidence is not None else (
            args.recipe_confidence if has_standard_error(args.evaluator) else None),
    )
    fields.update(overrides)
    return FiniteCCEConfig(**fields)


def run(config: FiniteCCEConfig, out: Path, args) -> dict:
    """Run one configuration, turning Ctrl-C into a resumable stop with a message."""
    try:
        with limited_threads(args.threads):
            return run_finite_cce(config, out, resume=args.resume, progress=not args.no_progress)
    except KeyboardInterrupt:
        print(f"\ninterrupted: the run in {out} resumes from its last finished iteration with --resume", file=sys.stderr)
        raise SystemExit(130)


def report(name: str, summary: dict, out: Path) -> None:
    """Print the headline numbers of a run."""
    fmt = lambda v: "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"  # noqa: E731
    print(
        f"[{name}] final exact V = {fmt(summary['final_exact_value'])}, G = "
        f"{[round(g, 4) for g in summary['final_exact_constraint']]} (alpha {summary['thresholds']}, "
        f"feasible: {summary['final_feasible']}); LP optimum V* = {fmt(summary['lp_value'])}, "
        f"gap {fmt(summary['optimality_gap'])}; {summary['iterations']} iterations in {summary['wall_seconds']:.1f} s"
    )
    print(f"[{name}] {fmt_fraction(summary)} of the LP optimum (V/V*; (V_worst - V)/(V_worst - V*) when minimised)")
    line = describe_final_estimate(summary)
    if line:
        print(f"[{name}] {line}")
    lp = summary.get("empirical_lp") or {}
    if "final_exact_value" in lp:
        print(f"[{name}] empirical-model LP on the same data (confidence {lp['confidence']}): exact V = "
              f"{fmt(lp['final_exact_value'])}, G = {[round(g, 4) for g in lp['final_exact_constraint']]}, "
              f"feasible: {lp['final_feasible']}, {fmt_fraction(lp)} of the optimum")
    print(f"[{name}] outputs in {out}")


def fmt_fraction(summary: dict) -> str:
    f = summary.get("fraction_of_lp_optimum")
    return "nan" if f is None or (isinstance(f, float) and math.isnan(f)) else f"{100 * f:.1f}%"


def read_rows(out: Path) -> list[dict]:
    from safe_cce.runloop import read_rows_csv

    return read_rows_csv(out / "metrics.csv")


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2))
