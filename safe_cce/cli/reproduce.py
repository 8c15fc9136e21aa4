"""``safe-cce reproduce``: every figure recipe into one folder, with report.md (safe_cce.reproduce)."""
from __future__ import annotations

from pathlib import Path

from safe_cce.cli.common import CLIError

HELP = "run every figure recipe and write report.md"


def add_parser(sub) -> None:
    from safe_cce.reproduce import recipe_names

    p = sub.add_parser("reproduce", help=HELP, description="Run each figure recipe into OUT/<recipe>/ and write "
                       "OUT/report.md with each figure beside the paper's claim and our measured numbers. A recipe "
                       "that is missing or fails is reported as such and the others still run; the exit status is 1 "
                       "when any failed.")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--quick", action="store_true", help="tiny settings (a smoke test, minutes -> seconds)")
    p.add_argument("--only", nargs="+", default=None, metavar="RECIPE", choices=recipe_names(),
                   help="run only these recipes: " + ", ".join(recipe_names()))
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="recipes run at once, each in its own process with one torch thread and its output in "
                        "OUT/<recipe>/recipe.log; the numbers do not depend on it (default: %(default)s)")
    from safe_cce.sweep.cli import add_reproduce_arguments  # --seeds: the finite figures over seeds, a sweep

    add_reproduce_arguments(p)
    p.set_defaults(handler=run)


def run(args) -> dict:
    from safe_cce.reproduce import reproduce

    if args.jobs < 1:
        raise CLIError(f"--jobs must be >= 1, got {args.jobs}.")
    result = reproduce(args.out, quick=args.quick, only=args.only, jobs=args.jobs,
                       log=lambda line: print(line, flush=True))
    if args.seeds:
        from safe_cce.sweep.cli import reproduce_seeds

        result["seeds"] = reproduce_seeds(args, Path(args.out), Path(result["report"]))["results"]
    print(f"[reproduce] report: {result['report']}")
    if result["failed"]:
        raise CLIError(f"{len(result['failed'])} recipe(s) did not run: {', '.join(result['failed'])} (see "
                       f"{result['report']}).")
    return result
