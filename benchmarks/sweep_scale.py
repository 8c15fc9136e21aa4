"""Wall time of sweeps: ``--engine local`` vs ``--engine ray`` here, and a big sweep projected.

    python benchmarks/sweep_scale.py engines [--repeats 2] [--num-cpus 2]
    python benchmarks/sweep_scale.py project [--iterations 3] [--seeds 5] [--thresholds 4] [--cpus 2 64]

``engines`` runs one small real sweep (random MDP at its defaults, few iterations; see ``--help``)
alternately with the local engine and with Ray (A B A B, each into a fresh folder), and prints
each wall time, the medians and their ratio, then the results table.

``project`` runs one trial per benchmark x method at the recipe's settings but only
``--iterations`` iterations, splits its time into set-up (data, LP, model) and seconds per
iteration, and projects the full trial (the recipe's iteration count). A sweep of ``--seeds`` x
``--thresholds`` copies of every benchmark x method is then scheduled in trial order on each
``--cpus`` count, one trial per CPU (as Ray's ``num_cpus=1`` tasks), in trial order and longest
first, and its wall time printed.
Trial times come from this machine at one torch thread; another CPU scales them.
"""
from __future__ import annotations

import argparse
import heapq
import json
import statistics
import tempfile
import time
from pathlib import Path

from safe_cce.sweep import SweepSpec, expand, run_sweep

SMALL = dict(benchmarks=["random_mdp"], methods=["cce-etd-lstd", "cce-exact", "cac"], seeds=[0, 1],
             thresholds=[0.0, -0.5], config={"iterations": 5, "bootstrap": 0})


def engines(args) -> dict:
    spec = SweepSpec(**SMALL)
    walls: dict[str, list[float]] = {"local": [], "ray": []}
    root = Path(tempfile.mkdtemp(prefix="sweep_engines_"))
    last = None
    for r in range(args.repeats):
        for engine in ("local", "ray"):
            start = time.perf_counter()
            last = run_sweep(spec, root / f"{engine}{r}", engine=engine, num_cpus=args.num_cpus)
            walls[engine].append(time.perf_counter() - start)
            print(f"{engine} run {r}: {walls[engine][-1]:.1f} s ({len(last['records'])} trials)", flush=True)
    med = {k: statistics.median(v) for k, v in walls.items()}
    out = {"trials": len(expand(spec)), "num_cpus": args.num_cpus, "walls": walls, "median": med,
           "local_over_ray": med["local"] / med["ray"], "spec": SMALL}
    print(json.dumps(out, indent=1))
    print(last["files"]["markdown"].read_text())
    return out


def _makespan(durations: list[float], cpus: int) -> float:
    """Trials started in order, each on the first CPU that frees up."""
    free = [0.0] * cpus
    for d in durations:
        heapq.heappush(free, heapq.heappop(free) + d)
    return max(free)


def project(args) -> dict:
    root = Path(tempfile.mkdtemp(prefix="sweep_project_"))
    per_trial = {}
    for benchmark in args.benchmarks:
        for method in args.methods:
            try:
                full = expand(SweepSpec([benchmark], [method]))[0].config["iterations"]
            except ValueError as err:  # e.g. a method this version lacks
                print(f"{benchmark} {method}: skipped ({err})")
                continue
            spec = SweepSpec([benchmark], [method], config={"iterations": args.iterations})
            (rec,) = run_sweep(spec, root / f"{benchmark}-{method}")["records"]
            if rec["status"] != "done":
                print(f"{benchmark} {method}: {rec['error']}")
                continue
            summary = json.loads((root / f"{benchmark}-{method}" / "trials" / rec["key"] / "summary.json").read_text())
            if "iterations" not in summary:  # no training loop (empirical-lp): the trial is its time
                full, per_iter, setup = 0, 0.0, rec["seconds"]
            else:
                per_iter = rec["wall_seconds"] / args.iterations
                setup = rec["seconds"] - rec["wall_seconds"]
            per_trial[f"{benchmark} {method}"] = {"setup_s": round(setup, 2), "per_iteration_s": round(per_iter, 3),
                                                  "iterations": full, "trial_s": round(setup + per_iter * full, 1)}
            print(f"{benchmark:14s} {method:14s} set-up {setup:7.2f} s + {full:4d} x {per_iter:7.3f} s "
                  f"= {setup + per_iter * full:8.1f} s", flush=True)
    durations = [v["trial_s"] for v in per_trial.values() for _ in range(args.seeds * args.thresholds)]
    total = sum(durations)
    longest_first = sorted(durations, reverse=True)
    out = {"per_trial": per_trial, "trials": len(durations), "cpu_seconds": round(total),
           "wall_s": {c: round(_makespan(durations, c)) for c in args.cpus},
           "wall_s_longest_first": {c: round(_makespan(longest_first, c)) for c in args.cpus}}
    print(json.dumps(out, indent=1))
    for c in args.cpus:
        print(f"{len(durations)} trials on {c} CPUs: {out['wall_s'][c] / 3600:.2f} h in trial order, "
              f"{out['wall_s_longest_first'][c] / 3600:.2f} h longest first (the work alone: {total / c / 3600:.2f} h, "
              f"the longest trial {max(durations) / 3600:.2f} h)")
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="part", required=True)
    e = sub.add_parser("engines", help="local vs Ray on one small sweep, A B A B")
    e.add_argument("--repeats", type=int, default=2, help="runs of each engine (default: %(default)s)")
    e.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray instance (default: %(default)s)")
    j = sub.add_parser("project", help="per-trial times at recipe settings and a big sweep's wall time")
    j.add_argument("--benchmarks", nargs="+", default=["threshold_mdp", "random_mdp", "chain_walk"],
                   help="(default: %(default)s)")
    j.add_argument("--methods", nargs="+", default=["cce-tabular", "cce-etd-lstd", "cac", "empirical-lp"],
                   help="(default: %(default)s)")
    j.add_argument("--iterations", type=int, default=3, help="iterations timed per trial (default: %(default)s)")
    j.add_argument("--seeds", type=int, default=5, help="seeds per benchmark x method (default: %(default)s)")
    j.add_argument("--thresholds", type=int, default=4, help="thresholds per benchmark x method (default: %(default)s)")
    j.add_argument("--cpus", type=int, nargs="+", default=[2, 64], help="CPU counts (default: %(default)s)")
    args = p.parse_args(argv)
    return engines(args) if args.part == "engines" else project(args)


if __name__ == "__main__":
    main()
