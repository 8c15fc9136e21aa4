"""``python -m safe_cce.sweep`` / ``safe-cce sweep``: a grid of pipeline runs and its results over seeds.

Building the parser imports no torch, so ``safe-cce --help`` stays fast; :func:`add_arguments`
fills ``safe-cce sweep``'s subparser and :func:`run_args` runs it.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

__all__ = ["add_arguments", "add_subparser", "add_reproduce_arguments", "reproduce_seeds", "build_parser", "spec_from_args", "run_args", "run", "main"]

DESCRIPTION = """\
Run a grid benchmark x method x threshold x config fields x seed, one pipeline run per folder
(OUT/trials/<benchmark>/<method>/alpha=<a>/.../seed=<s>/), then write OUT/trials.csv (each seed),
OUT/results.csv and OUT/results.md (mean +- std and worst seed over seeds per benchmark x method
x threshold) and OUT/<benchmark>_vs_threshold.png. Running the same command again skips the
finished trials, resumes interrupted ones from their checkpoint and retries failed ones.
Settings: the config's defaults < the benchmark's preset (safe_cce.pipelines.presets; for ETD/PTD its
TD_PRESETS) < --spec < flags; alpha and gamma are the benchmark's own unless set."""

EPILOG = """\
methods: cce-<evaluator>, one per evaluator of safe_cce.pipelines.config.EVALUATORS{methods};
  cac (constrained actor-critic, online); empirical-lp (the LP on the behaviour data's model).

examples:
  python -m safe_cce.sweep --benchmarks random_mdp --methods cce-etd-lstd cac --seeds 0 1 2 \\
      --thresholds 0 1 --set iterations=20 --out runs/sweep
  safe-cce sweep --spec sweep.json --out runs/sweep --engine ray --num-cpus 2
  safe-cce sweep --spec sweep.json --out /shared/sweep --engine ray --address auto   # a Ray cluster

On a cluster, OUT must be shared storage mounted at the same path on every node (NFS, EFS,
Lustre) and safe_cce installed on every node: each task writes its trial folder itself."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The sweep's flags (torch-free)."""
    p.add_argument("--out", required=True, type=Path, help="sweep folder (on a cluster: shared storage)")
    p.add_argument("--spec", default=None, metavar="JSON",
                   help="a JSON spec with benchmarks, methods, seeds, thresholds, config, method_config, grid "
                        "(see safe_cce.sweep.spec); flags override or extend it")
    p.add_argument("--benchmarks", nargs="+", default=None, metavar="NAME",
                   help="chain_walk, random_mdp, threshold_mdp (default: the spec's)")
    p.add_argument("--methods", nargs="+", default=None, metavar="METHOD", help="methods (see below; default: the spec's)")
    p.add_argument("--seeds", nargs="+", type=int, default=None, metavar="S", help="config seeds (default: the spec's, else 0)")
    p.add_argument("--thresholds", nargs="+", default=None, metavar="A",
                   help="constraint thresholds for every benchmark (numbers), or per benchmark as NAME=A1,A2 "
                        "(default: each benchmark's alpha)")
    p.add_argument("--set", action="append", default=None, metavar="KEY=VALUE", dest="set_",
                   help="a config field of every method that has it, or env.<argument> of the benchmark "
                        "(repeatable; VALUE is JSON, else a string), e.g. --set iterations=20 --set env.gamma=0.95")
    p.add_argument("--grid", nargs="+", action="append", default=None, metavar=("KEY", "VALUE"),
                   help="an extra grid axis: KEY V1 V2 ... (repeatable), e.g. --grid samples 50 100")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local: the trials one after another in this process; ray: one Ray task per trial, "
                        "1 CPU and 1 torch thread each (default: %(default)s)")
    p.add_argument("--num-cpus", type=int, default=None,
                   help="CPUs of the local Ray instance, i.e. trials at once (default: all of this machine's)")
    p.add_argument("--address", default=None,
                   help="join a running Ray cluster instead (e.g. auto, or ray://host:10001); --num-cpus is then "
                        "ignored")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_subparser(sub) -> argparse.ArgumentParser:
    """Add ``sweep`` to a subparsers object (``safe-cce sweep``); run it with :func:`run_args`."""
    p = sub.add_parser("sweep", help="a grid of runs over benchmarks x methods x thresholds x seeds, here or on Ray",
                       description=DESCRIPTION, epilog=EPILOG.format(methods=""),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return p


def build_parser(methods: Sequence[str] | None = None) -> argparse.ArgumentParser:
    listed = f" ({', '.join(m for m in methods if m.startswith('cce-'))})" if methods else ""
    p = argparse.ArgumentParser(prog="python -m safe_cce.sweep", description=DESCRIPTION,
                                epilog=EPILOG.format(methods=listed), formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return p


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _thresholds(tokens: list[str]) -> list | dict:
    if not any("=" in t for t in tokens):
        values = [_value(t) for t in tokens]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            raise ValueError(f"--thresholds takes numbers, or NAME=A1,A2 per benchmark; got {tokens}.")
        return values
    out = {}
    for t in tokens:
        name, sep, values = t.partition("=")
        if not sep or not name:
            raise ValueError(f"--thresholds: mix of plain numbers and NAME=A1,A2 in {tokens}; use one form.")
        try:
            out[name] = [float(v) for v in values.split(",") if v]
        except ValueError:
            raise ValueError(f"--thresholds {t}: the thresholds must be numbers, e.g. {name}=0,0.5.") from None
    return out


def spec_from_args(args) -> Any:
    """The SweepSpec of --spec with the flags applied."""
    from safe_cce.sweep.spec import SweepSpec, load_spec

    spec = load_spec(args.spec) if args.spec else SweepSpec(benchmarks=[], methods=[])
    for name in ("benchmarks", "methods", "seeds"):
        if getattr(args, name) is not None:
            setattr(spec, name, list(getattr(args, name)))
    if args.thresholds is not None:
        spec.thresholds = _thresholds(args.thresholds)
    for item in args.set_ or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects KEY=VALUE (e.g. --set iterations=20), got {item!r}.")
        spec.config = {**spec.config, key.strip(): _value(value)}
    for axis in args.grid or []:
        if len(axis) < 2:
            raise ValueError(f"--grid expects KEY V1 [V2 ...] (e.g. --grid samples 50 100), got {axis}.")
        spec.grid = {**spec.grid, axis[0]: [_value(v) for v in axis[1:]]}
    return spec


def run_args(args) -> dict:
    """Run the sweep of parsed arguments, reporting progress and the results table on stdout."""
    from safe_cce.sweep.engine import run_sweep
    from safe_cce.sweep.spec import expand

    spec = spec_from_args(args)
    total = len(expand(spec))
    if args.num_cpus is not None and args.num_cpus < 1:
        raise ValueError(f"--num-cpus must be >= 1, got {args.num_cpus}.")
    print(f"[sweep] {total} trials over {len(spec.benchmarks)} benchmark(s) and {len(spec.seeds)} seed(s) -> {args.out} "
          f"(engine {args.engine})", flush=True)
    from tqdm.auto import tqdm

    bar = tqdm(total=total, disable=args.no_progress, desc="trials")

    def on_trial(record: dict) -> None:
        bar.update(1)
        if record["status"] == "failed":
            bar.write(f"[sweep] failed: {record['key']}: {record['error']}")

    try:
        result = run_sweep(spec, args.out, engine=args.engine, num_cpus=args.num_cpus, address=args.address,
                           on_trial=on_trial)
    except KeyboardInterrupt:
        bar.close()
        print(f"\n[sweep] interrupted: run the same command again to resume (finished trials in {args.out} are "
              "skipped, interrupted ones resume from their checkpoint)", file=sys.stderr)
        raise SystemExit(130) from None
    bar.close()
    counts = {s: sum(r["status"] == s for r in result["records"]) for s in ("done", "skipped", "failed")}
    print(result["files"]["markdown"].read_text())
    earlier = f" (and {len(result['earlier'])} finished trial(s) of earlier grids in the tables)" if result.get("earlier") else ""
    print(f"[sweep] {counts['done']} run, {counts['skipped']} already finished, {counts['failed']} failed, in "
          f"{result['seconds']:.1f} s{earlier}; results in {args.out}: results.md, results.csv, trials.csv, "
          + ", ".join(p.name for p in result["files"]["figures"]))
    failed = [r for r in result["records"] if r["status"] == "failed"]
    if failed:
        raise ValueError(f"{len(failed)} of {total} trial(s) failed (first: {failed[0]['key']}: {failed[0]['error']}); "
                         f"each folder's error.txt has the traceback, and running the same command again retries them.")
    return result


def add_reproduce_arguments(p: argparse.ArgumentParser) -> None:
    """``safe-cce reproduce``'s --seeds, --engine, --num-cpus and --address (torch-free)."""
    p.add_argument("--seeds", nargs="+", type=int, default=None, metavar="S",
                   help="also run the finite figures' methods over these seeds (a sweep into OUT/seeds/) and add "
                        "their mean +- std table to report.md, e.g. --seeds 0 1 2 3 4")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="the seeds sweep's engine (default: %(default)s)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray instance (default: all)")
    p.add_argument("--address", default=None, help="join a running Ray cluster (e.g. auto)")


def reproduce_seeds(args, out: Path, report: Path) -> dict:
    """Run the figures over ``args.seeds`` into ``out/seeds`` and append its table to ``report``."""
    from safe_cce.sweep.paper import paper_spec, run_paper_seeds
    from safe_cce.sweep.spec import expand

    total = len(expand(paper_spec(args.seeds, quick=args.quick)))
    print(f"[reproduce] seeds {args.seeds}: {total} trials -> {out / 'seeds'} (engine {args.engine})", flush=True)
    result = run_paper_seeds(out / "seeds", args.seeds, quick=args.quick, engine=args.engine, num_cpus=args.num_cpus,
                             address=args.address)
    table = result["markdown"].split("\n", 1)[1]  # without its title
    report.write_text(report.read_text() + f"\n## Over seeds {', '.join(map(str, args.seeds))} (`seeds/`, "
                      f"{len(result['records'])} trials in {result['seconds']:.0f} s, engine {args.engine})\n" + table)
    print(f"[reproduce] seeds: {result['seconds']:.1f} s; table in {report} and {out / 'seeds' / 'results.md'}")
    return result


def run(argv: Sequence[str] | None = None) -> dict:
    """Parse ``argv`` and run; raises on bad input."""
    from safe_cce.sweep.methods import method_names

    return run_args(build_parser(method_names()).parse_args(argv))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; a one-line ``error:`` for bad input, exit status 0 / 1 / 2 (usage) / 130."""
    try:
        run(argv)
    except SystemExit as err:
        return err.code if isinstance(err.code, int) else 0
    except (ValueError, FileNotFoundError, FileExistsError, ImportError) as err:
        print(f"safe-cce sweep: error: {err}", file=sys.stderr)
        return 1
    return 0
