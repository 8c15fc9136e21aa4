"""Shared command-line plumbing of the finite-benchmark recipes."""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

from safe_cce.cli.common import CCE_CHOICES, CCE_HELP, add_no_certify_flag
from safe_cce.utils.flags import add_config_flags, config_kwargs
from safe_cce.pipelines.config import FiniteCCEConfig, has_standard_error
from safe_cce.pipelines.finite_cce import run_finite_cce
from safe_cce.pipelines.summary import claim_lines, describe_final_estimate, describe_lp
from safe_cce.utils.plotting import value_constraint_panels as curves_panels  # noqa: F401 (Figs. 3/4/6/7; train cce)
from safe_cce.pipelines.checks import CheckedArgumentParser
from safe_cce.utils.formatting import fmt as fmt_number
from safe_cce.utils.threads import add_threads_argument, limited_threads


# the FiniteCCEConfig fields every finite recipe takes as flags (safe_cce.utils.flags), in --help order
# around the hand-written --gamma / --alpha and --confidence
FLAGS_BEFORE_ENV = ("seed", "iterations", "samples", "elite_fraction")
FLAGS_BEFORE_CONFIDENCE = ("evaluator", "data_steps", "data_envs", "dataset", "covariance", "smoothing",
                           "std_smoothing", "weighting", "infeasible_rank", "margin")
FLAGS_AFTER_CONFIDENCE = ("certify", "holdout_fraction", "certificate_bound", "signal_range", "cross_fit", "ladder",
                          "ladder_iterations", "ladder_steps", "anchor_count", "anchor_rare", "bootstrap", "device")
CONFIG_FLAGS = FLAGS_BEFORE_ENV + FLAGS_BEFORE_CONFIDENCE + FLAGS_AFTER_CONFIDENCE


def finite_parser(doc: str, *, out: str, defaults: dict) -> argparse.ArgumentParser:
    """The common flags; ``defaults`` overrides FiniteCCEConfig's and the env's (``gamma``, ``alpha``) defaults.

    The :data:`CONFIG_FLAGS` are generated from FiniteCCEConfig (its docstring's help);
    ``--gamma`` and ``--alpha`` go into ``env_kwargs``, and ``--confidence``'s default depends on
    ``--evaluator`` (see :func:`config_from_args`), so those three are written here.
    """
    fields = {f.name for f in dataclasses.fields(FiniteCCEConfig)}
    config_defaults = {k: v for k, v in defaults.items() if k in fields}
    flags = dict(defaults=config_defaults, choices=CCE_CHOICES, help_overrides=CCE_HELP)
    p = CheckedArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path(out), help="output folder (default: %(default)s)")
    add_config_flags(p, FiniteCCEConfig, FLAGS_BEFORE_ENV, **flags)
    p.add_argument("--gamma", type=float, default=defaults.get("gamma"), help="discount (default: the benchmark's)")
    p.add_argument("--alpha", type=float, nargs="+", default=defaults.get("alpha"),
                   help="constraint thresholds, one per constraint (default: %(default)s)")
    add_config_flags(p, FiniteCCEConfig, FLAGS_BEFORE_CONFIDENCE, **flags)
    confidence = defaults.get("confidence", FiniteCCEConfig().confidence)
    p.add_argument("--confidence", type=float, default=None,
                   help="select against the upper bound G + z std at this one-sided level in [0.5, 1) (the tabular "
                        "evaluator's delta-method std; 0.5 tests the estimate itself). Default: "
                        f"{confidence} with --evaluator tabular; the other evaluators have no std (use --margin)")
    p.set_defaults(recipe_confidence=confidence)
    add_config_flags(p, FiniteCCEConfig, FLAGS_AFTER_CONFIDENCE, **flags)
    add_no_certify_flag(p)
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_threads_argument(p)
    return p


def script(main) -> None:
    """Run a recipe's ``main`` as a script: a user error is one line on stderr and exit status 1.

    Bad flags are usage errors already (the checked parser); this covers what the library refuses
    later (e.g. ``--alpha`` of the wrong length, an env argument out of range, a used ``--out``).
    """
    from safe_cce.trainers.checkpoint import CheckpointError

    try:
        main(sys.argv[1:])
    except (ValueError, TypeError, FileExistsError, FileNotFoundError, CheckpointError) as err:
        print(f"{Path(sys.argv[0]).stem}: error: {err}", file=sys.stderr)
        raise SystemExit(1) from None


def config_from_args(args, benchmark: str, env_kwargs: dict, **overrides) -> FiniteCCEConfig:
    """The run's config: the flags' fields, ``--gamma`` / ``--alpha`` into ``env_kwargs``, then ``overrides``."""
    env_kwargs = dict(env_kwargs)
    if args.gamma is not None:
        env_kwargs["gamma"] = args.gamma
    if args.alpha is not None:
        env_kwargs["alpha"] = args.alpha
    fields = dict(
        benchmark=benchmark, env_kwargs=env_kwargs, **config_kwargs(args, FiniteCCEConfig, CONFIG_FLAGS),
        confidence=args.confidence if args.confidence is not None else (
            args.recipe_confidence if has_standard_error(args.evaluator) else None),
    )
    if args.no_certify:
        fields["certify"] = None
    fields.update(overrides)
    return FiniteCCEConfig(**fields)


def run(config: FiniteCCEConfig, out: Path, args) -> dict:
    """Run one configuration, turning Ctrl-C into a resumable stop with a message."""
    try:
        with limited_threads(args.threads):
            return run_finite_cce(config, out, resume=args.resume, progress=not args.no_progress)
    except FileExistsError as err:  # the library names its argument (resume=True); a recipe's user has a flag
        from safe_cce.trainers.runloop import RESUME_HINT

        raise FileExistsError(str(err).replace(RESUME_HINT, "pass --resume to continue it, or choose another "
                                                            "--out.")) from None
    except KeyboardInterrupt:
        hint = (f"the run in {out} resumes from its last finished iteration with --resume"
                if (out / "checkpoint.pt").is_file() else "no iteration had finished: run the command again")
        print(f"\ninterrupted: {hint}", file=sys.stderr)
        raise SystemExit(130)


def report(name: str, summary: dict, out: Path) -> None:
    """Print the headline numbers of a run."""
    fmt = lambda v: "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"  # noqa: E731
    print(
        f"[{name}] final exact V = {fmt(summary['final_exact_value'])}, G = "
        f"{[round(g, 4) for g in summary['final_exact_constraint']]} (alpha {fmt_number(summary['thresholds'], 6)}, "
        f"feasible: {summary['final_feasible']}); {describe_lp(summary, fmt)}; "
        f"{summary['iterations']} iterations in {summary['wall_seconds']:.1f} s"
    )
    print(f"[{name}] {fmt_fraction(summary)} of the LP optimum (V/V*; (V_worst - V)/(V_worst - V*) when minimised or V* <= 0)")
    if "certificate" in summary or summary.get("config", {}).get("certify") is None:
        for line in claim_lines(summary):
            print(f"[{name}] {line}")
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
    from safe_cce.trainers.runloop import read_rows_csv

    return read_rows_csv(out / "metrics.csv")


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2))
