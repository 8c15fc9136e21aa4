"""The ``safe-cce`` command line (also ``python -m safe_cce``): argparse and printing only.

::

    safe-cce collect  BENCHMARK --steps T [--envs B] [--behaviour uniform] [--seed S] --out DIR
    safe-cce train    {cce,cac} BENCHMARK --out DIR [--dataset DIR] [--iterations N] [--resume]
    safe-cce evaluate POLICY.pt|RUN_DIR [--benchmark NAME] [--monte-carlo]
    safe-cce solve    BENCHMARK
    safe-cce reproduce --out DIR [--quick] [--only NAME ...] [--seeds S ...]
    safe-cce sweep    --out DIR --benchmarks ... --methods ... --seeds ... [--engine ray]

Every subcommand has ``--help``. Each lives in its own module of this package with
``add_parser(subparsers)`` (which sets ``handler``, and optionally ``validate``: the torch-free
checks run before torch is loaded) and ``run(args)``; :data:`COMMANDS` lists them,
so a new subcommand is one module and one entry. The commands are thin layers over the library:
:func:`safe_cce.data.torchrl_dataset.collect_benchmark` (collect), :func:`safe_cce.pipelines.finite_cce.run_finite_cce` and
:func:`safe_cce.pipelines.finite_cac.run_finite_cac` (train), :func:`safe_cce.pipelines.policy_evaluation.evaluate_policy_file`
(evaluate), :func:`safe_cce.baselines.full_model.benchmark_optima` (solve), :func:`safe_cce.reproduce.reproduce`
(reproduce). Settings are checked (:mod:`safe_cce.pipelines.checks`) before anything slow starts.

:func:`main` returns an exit status (0 ok, 1 error, 2 usage, 130 interrupted) and prints a one-line
``safe-cce: error: ...`` for bad input (``--traceback`` shows the Python traceback instead);
:func:`run` returns the command's result and raises.
"""
from __future__ import annotations

import argparse
import sys
from typing import Any, Sequence

from safe_cce.cli import collect, evaluate, reproduce, solve, sweep, train
from safe_cce.cli.common import BENCHMARK_NAMES, EVALUATORS, FINITE_NAMES, CLIError
from safe_cce.pipelines.checks import CheckedArgumentParser
from safe_cce.utils.threads import add_threads_argument, limited_threads

__all__ = ["main", "run", "build_parser", "COMMANDS", "CLIError", "BENCHMARK_NAMES", "FINITE_NAMES", "EVALUATORS"]

# name -> module with add_parser(subparsers) and run(args), in the order of `safe-cce --help`
COMMANDS = {"collect": collect, "train": train, "evaluate": evaluate, "solve": solve, "reproduce": reproduce,
            "sweep": sweep}

_EPILOG = """\
examples:
  safe-cce solve threshold_mdp
  safe-cce collect threshold_mdp --steps 100 --envs 200 --seed 0 --out data/threshold
  safe-cce train cce threshold_mdp --dataset data/threshold --out runs/thr --iterations 50
  safe-cce train cce threshold_mdp --dataset data/threshold --out runs/thr --iterations 80 --resume
  safe-cce train cac random_mdp --out runs/cac --iterations 100
  safe-cce evaluate runs/thr --monte-carlo
  safe-cce reproduce --out runs/paper [--quick]

benchmarks: chain_walk, random_mdp, scarce_cmdp, threshold_mdp (finite, exact model), vehicle (continuous
state); or a model file FILE.npz / FILE.pt of your own finite CMDP (solve, collect, train, evaluate).
"""


def build_parser() -> argparse.ArgumentParser:
    parser = CheckedArgumentParser(
        prog="safe-cce", description="Offline safe RL with the off-policy constrained cross-entropy method "
        "(Off-Pol-CCE): collect behaviour data, train, evaluate, solve and reproduce the paper's figures.",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    add_threads_argument(parser)
    parser.add_argument("--traceback", action="store_true", help="show the Python traceback of an error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMANDS.values():
        module.add_parser(sub)
    return parser


# the parsed arguments of the command running now (main's Ctrl-C hint reads them)
_CURRENT: dict[str, Any] = {}


def run(argv: Sequence[str] | None = None) -> Any:
    """Parse ``argv`` and run the command; returns its result (a dict) and raises on errors."""
    parser = build_parser()
    _CURRENT.clear()
    args = parser.parse_args(argv)
    _CURRENT["args"] = args
    if args.version:
        from safe_cce import __version__

        print(f"safe-cce {__version__}")
        return {"version": __version__}
    if args.command is None:
        parser.print_help()
        return None
    validate = getattr(args, "validate", None)
    if validate is not None:  # the checks that need no torch: a mistyped name is answered at once
        validate(args)
    with limited_threads(args.threads):
        return args.handler(args)


def _user_message(err: BaseException) -> str | None:
    """The one line to show for a user error, or None for a bug (shown with its traceback)."""
    # the trainers' error types, from the modules already loaded (an error of an unloaded module cannot
    # have been raised, and importing them would load torch just to print a usage mistake)
    kinds = tuple(getattr(sys.modules.get(module), name, None) for module, name in (
        ("safe_cce.trainers.checkpoint", "CheckpointError"), ("safe_cce.trainers.runloop", "RunLockedError")))
    if isinstance(err, (CLIError, ValueError, FileExistsError, TypeError, *(k for k in kinds if k is not None))):
        return str(err)
    if isinstance(err, OSError):  # a file or folder that cannot be read or written
        where = f": {err.filename}" if getattr(err, "filename", None) else ""
        return f"{err.strerror or err}{where}" if err.strerror else str(err)
    text = str(err)
    if isinstance(err, MemoryError) or "can't allocate memory" in text or "out of memory" in text.lower():
        return f"out of memory ({text.splitlines()[0][:200] if text else type(err).__name__}); use smaller settings."
    return None


def _interrupted_hint() -> str:
    """What to do after Ctrl-C: ``--resume`` only where it works (a training run with a checkpoint)."""
    from pathlib import Path

    args = _CURRENT.get("args")
    if getattr(args, "command", None) == "train" and getattr(args, "out", None) is not None:
        if (Path(args.out) / "checkpoint.pt").is_file():
            return f"the run in {args.out} resumes from its last finished iteration with --resume"
        return "no iteration had finished, so there is nothing to resume: run the command again"
    if getattr(args, "command", None) == "sweep":
        return "run the same command again to resume the sweep"
    return "nothing was kept; run the command again"


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """The library's warnings as one line each (no source location)."""
    print(f"safe-cce: warning: {message}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``safe-cce``; returns the exit status (0 ok, 1 error, 2 usage, 130 interrupted)."""
    import warnings

    argv = list(sys.argv[1:] if argv is None else argv)
    show_tb = "--traceback" in argv
    try:
        with warnings.catch_warnings():
            if not show_tb:
                warnings.showwarning = _show_warning
            run(argv)
    except SystemExit as err:  # argparse usage errors and --help
        return err.code if isinstance(err.code, int) else (0 if err.code is None else 1)
    except KeyboardInterrupt:
        print(f"\nsafe-cce: interrupted; {_interrupted_hint()}", file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001
        msg = None if show_tb else _user_message(err)
        if msg is None:
            raise
        print(f"safe-cce: error: {msg}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
