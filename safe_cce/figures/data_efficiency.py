"""Data efficiency: exact V/V* and infeasible share against dataset size, per estimator.

    python -m recipes.data_efficiency --out runs/data_efficiency

For each benchmark (chain walk at alpha 8, random MDP at alpha -0.5), each dataset size (uniform
behaviour, 10-step paths on the chain, 20-step paths from state 0 on the random MDP) and each seed,
runs CCE with the tabular evaluator (95% confidence bound), CCE with closed-form ETD (the paper's
estimator, margin 0) and the empirical-model LP (same bound), all on the same data, and judges
each final policy exactly. One search budget for both CCE runs (--iterations, --samples), smaller
than the recipes' so the grid stays affordable. Closed-form ETD costs time and memory linear in T
(its one-hot features are dense [T, S]), so it runs up to --etd-max-transitions.

The grid runs as sweeps (safe_cce.sweep, into out/sweep/<benchmark>-{all,etd}/: one trial folder each,
finished trials skipped and interrupted ones resumed on a rerun; --engine ray runs them as Ray tasks).
Writes results.csv (one row per trial), summary.json (mean, worst and infeasible share per
benchmark x method x size) and fig_data_efficiency.png; a failed trial makes the run fail, naming it.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

from tqdm.auto import tqdm

from safe_cce.pipelines.checks import CheckedArgumentParser
from safe_cce.sweep import SweepSpec, run_sweep
from safe_cce.sweep.engine import ENGINES
from safe_cce.utils.plotting import plot_curves
from safe_cce.utils.threads import add_threads_argument, limited_threads

BENCHMARKS = {
    "chain_walk": dict(env_kwargs={"alpha": [8.0]}, data_steps=10, infeasible_rank="violation"),
    "random_mdp": dict(env_kwargs={"alpha": [-0.5], "initial_state": 0}, data_steps=20, infeasible_rank="violation"),
}
METHODS = ("cce-tabular", "cce-etd-lstd", "empirical-lp")


def parser() -> argparse.ArgumentParser:
    p = CheckedArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/data_efficiency"), help="output folder (default: %(default)s)")
    p.add_argument("--benchmarks", nargs="+", choices=sorted(BENCHMARKS), default=sorted(BENCHMARKS),
                   help="benchmarks (default: %(default)s)")
    p.add_argument("--sizes", type=int, nargs="+", default=[1_000, 10_000, 100_000, 1_000_000],
                   help="dataset sizes in transitions (default: %(default)s)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="seeds (default: %(default)s)")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS), help="methods (default: all)")
    p.add_argument("--iterations", type=int, default=60, help="CE iterations of both CCE runs (default: %(default)s)")
    p.add_argument("--samples", type=int, default=200, help="samples per CE iteration (default: %(default)s)")
    p.add_argument("--confidence", type=float, default=0.99,
                   help="one-sided level of the tabular/LP bound in [0.5, 1) (default: %(default)s)")
    p.add_argument("--etd-max-transitions", type=int, default=10_000,
                   help="largest dataset ETD runs on (default: %(default)s)")
    p.add_argument("--engine", choices=ENGINES, default="local",
                   help="run the trials here, one at a time, or as Ray tasks (safe_cce.sweep; default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_threads_argument(p)
    return p


def overrides(benchmark: str, method: str, args) -> dict:
    """The config fields of one trial over the class defaults and the presets (the sweep's order, below).

    The data-efficiency search: rank-weighted elites moving the mean all the way, a slowly shrinking
    std, no bootstrap; the tabular evaluator and the LP test the one-sided ``--confidence`` bound,
    ETD (no standard error) the estimate itself with margin 0. One split (``cross_fit=False``, which
    the random MDP's preset turns on): the study's figures were measured so, and it runs many trials.
    Half held out (the chain walk's preset holds out 3/4, a choice for its 10^6 transitions; the study's
    smallest datasets need half for the search).
    """
    spec = BENCHMARKS[benchmark]
    return dict(iterations=args.iterations, samples=args.samples, data_steps=spec["data_steps"],
                confidence=None if method == "cce-etd-lstd" else args.confidence,
                infeasible_rank=spec["infeasible_rank"], weighting="rank", smoothing=1.0, std_smoothing=0.2,
                bootstrap=0, cross_fit=False, holdout_fraction=0.5)


def data_envs(benchmark: str, size: int) -> int:
    """Trajectories of ``BENCHMARKS[benchmark]["data_steps"]`` steps that make ``size`` transitions."""
    return max(1, size // BENCHMARKS[benchmark]["data_steps"])


def sweep_specs(args) -> dict[str, SweepSpec]:
    """The grid as sweeps (:mod:`safe_cce.sweep`): per benchmark one over every size, one over ETD's sizes.

    Each trial's config is the sweep's: :func:`safe_cce.sweep.methods.build_config` (the class
    defaults < the benchmark's presets < :func:`overrides` < the trial's threshold and seed); the
    ``data_envs`` axis is the dataset size.
    """
    specs = {}
    for b in args.benchmarks:
        spec = BENCHMARKS[b]
        env = {f"env.{k}": v for k, v in spec["env_kwargs"].items() if k != "alpha"}
        for group, methods, sizes in (
                ("all", [m for m in args.methods if m != "cce-etd-lstd"], args.sizes),
                ("etd", [m for m in args.methods if m == "cce-etd-lstd"],
                 [n for n in args.sizes if n <= args.etd_max_transitions])):
            if not methods or not sizes:
                continue
            specs[f"{b}-{group}"] = SweepSpec(
                benchmarks=[b], methods=methods, seeds=list(args.seeds), thresholds=[spec["env_kwargs"]["alpha"]],
                config={**env, **{k: v for k, v in overrides(b, methods[0], args).items() if k != "confidence"}},
                method_config={m: {"confidence": overrides(b, m, args)["confidence"]} for m in methods},
                grid={"data_envs": sorted({data_envs(b, n) for n in sizes})})
    return specs


def aggregate(rows: list[dict]) -> dict:
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["benchmark"], r["method"], r["transitions"]), []).append(r)
    out = {}
    for (b, m, n), rs in sorted(groups.items()):
        fr = [r["fraction_of_lp_optimum"] for r in rs]
        out.setdefault(b, {}).setdefault(m, {})[str(n)] = {
            "seeds": [r["seed"] for r in rs], "fraction": fr, "mean": sum(fr) / len(fr), "worst": min(fr),
            "infeasible_share": sum(not r["feasible"] for r in rs) / len(rs)}
    return out


def main(argv: list[str] | None = None) -> dict:
    args = parser().parse_args(argv)
    if min(args.sizes) < 20:  # --samples and --seeds: the one range check (safe_cce.pipelines.checks.RANGES)
        parser().error("argument --sizes: must be >= 20 transitions (the random MDP's paths are 20 steps)")
    with limited_threads(args.threads):
        return _run(args)


def _run(args) -> dict:
    args.out.mkdir(parents=True, exist_ok=True)
    trials = [(b, n, s, m) for b in args.benchmarks for n in args.sizes for s in args.seeds for m in args.methods
              if not (m == "cce-etd-lstd" and n > args.etd_max_transitions)]
    bar = tqdm(total=len(trials), disable=args.no_progress, desc="trials")
    records = {}
    for name, spec in sweep_specs(args).items():  # finished trials are skipped, interrupted ones resumed
        result = run_sweep(spec, args.out / "sweep" / name, engine=args.engine, on_trial=lambda r: bar.update())
        records.update({(r["benchmark"], r["data_envs"], r["seed"], r["method"]): r for r in result["records"]})
    bar.close()
    failed = [r for r in records.values() if r["status"] == "failed"]
    if failed:
        raise RuntimeError(f"{len(failed)} of {len(records)} trials failed (first: {failed[0]['key']}: "
                           f"{failed[0]['error']}); see error.txt in their folders under {args.out / 'sweep'}.")
    rows = []
    for b, n, s, m in trials:
        r = records[(b, data_envs(b, n), s, m)]
        rows.append({"benchmark": b, "method": m, "transitions": n, "seed": s, "fraction_of_lp_optimum": r["ratio"],
                     "exact_value": r["value"], "exact_constraint": r["constraint"][0], "feasible": r["feasible"],
                     "wall_seconds": r.get("wall_seconds", math.nan)})
    with open(args.out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    agg = aggregate(rows)
    (args.out / "summary.json").write_text(json.dumps(agg, indent=2))
    panels = []
    for b, methods in agg.items():
        frac = {m: [v["mean"] for v in d.values()] for m, d in methods.items()}
        xs = {m: [int(k) for k in d] for m, d in methods.items()}
        infeas = {m: [v["infeasible_share"] for v in d.values()] for m, d in methods.items()}
        panels.append({"ylabel": f"{b}: exact V/V* (mean over seeds)", "curves": frac, "xs": xs, "logx": True,
                       "hlines": {"optimum": 1.0}})
        panels.append({"ylabel": f"{b}: share infeasible", "curves": infeas, "xs": xs, "logx": True})
    plot_curves(args.out / "fig_data_efficiency.png", panels, title="Data efficiency (exact evaluation, seeds "
                f"{args.seeds[0]}-{args.seeds[-1]})", xlabel="transitions in the dataset")
    for b, methods in agg.items():
        for m, d in methods.items():
            print(f"[{b}] {m}: " + "; ".join(f"n={k}: mean {v['mean']:.3f}, worst {v['worst']:.3f}, "
                                              f"infeasible {v['infeasible_share']:.0%}" for k, v in d.items()))
    print(f"results in {args.out}")
    return agg
