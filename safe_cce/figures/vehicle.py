"""Off-Pol-CCE vs constrained actor-critic on the straight-path vehicle (the paper's Fig. 9).

    python -m recipes.vehicle --out runs/vehicle

Collects one behaviour dataset (a feedback steering controller mixed with uniform, from the
fixed start state of beta), runs Off-Pol-CCE on it (ETD inside constrained CEM over a small
MLP softmax policy) and CAC online (as many env samples as the dataset holds, by default),
then evaluates, with the same Monte Carlo runs from the start state (10 runs of 400 steps,
gamma 0.9, alpha_1 = 1), both learned policies beside the baselines: behaviour cloning of the
data (the start of both methods), the behaviour policy, the behaviour's controller without its
noise, and an online reference: the best of a search over the controller's gains that drives
the env itself (online, not offline; its env steps are reported). Writes into --out:

  fig9_value_constraint.png   discounted V and G accumulated over the first --plot-steps
                              steps (mean +- standard error over the runs), every policy
  fig9_trajectories.png       y over x for a few runs of each policy
  metrics.csv                 the training history of both methods (column "method")
  curves.csv                  the Fig. 9 curves (mean and SE per step and policy)
  summary.json                config, final Monte Carlo V and G of each policy (mean, SE, runs),
                              samples used, the online search ("online_upper_bound": grid,
                              env steps, best gains), wall times
  cce/, cac/                  each method's checkpoint.pt, metrics.csv, final_policy.pt
  dataset/                    the behaviour dataset (reused by --resume)

An interrupted run continues with --resume (same arguments; --iterations and --cac-steps may
grow). Settings beyond the flags are the defaults of safe_cce.vehicle.pipeline.VehicleConfig.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import torch

from safe_cce.modules.rollouts import mean_and_standard_error
from safe_cce.utils.flags import add_config_flags, config_kwargs
from safe_cce.utils.formatting import fmt_se
from safe_cce.utils.plotting import METHOD_COLOURS, method_style, plot_curves, plot_trajectories
from safe_cce.vehicle.steering_behaviour import SteeringControllerBehaviour, noiseless
from safe_cce.utils.threads import add_threads_argument, limited_threads
from safe_cce.vehicle.online_gain_search import DEFAULT_GAIN_GRID, controller_gain_search, gain_grid
from safe_cce.vehicle.pipeline import (
    VehicleConfig,
    initial_theta,
    clone_behaviour,
    make_behaviour,
    make_policy,
    make_vehicle_env,
    monte_carlo,
    run_vehicle_cac,
    run_vehicle_cce,
    vehicle_dataset,
    vehicle_policy,
    write_rows_csv,
)

TRAJECTORIES_PER_POLICY = 3
ONLINE = "gain search (online)"
# the learned policies stand out; the baselines are thinner, the online reference dashed
# the methods in their colour of every figure (safe_cce.utils.plotting.METHOD_COLOURS; Off-Pol-CCE: its evaluator's)
STYLES = {"Off-Pol-CCE": {"linewidth": 2.2}, "CAC": {"color": METHOD_COLOURS["cac"], "linewidth": 1.6},
          "behaviour cloning": {"color": "#8c6d31", "linewidth": 1.2}, "behaviour": {"color": "#393b79", "linewidth": 1.2},
          "noiseless controller": {"color": "k", "linestyle": ":", "linewidth": 1.6},
          ONLINE: {"color": "0.45", "linestyle": "--", "linewidth": 1.4}}


# the VehicleConfig fields taken as flags (safe_cce.utils.flags), with help for the command line
# (VehicleConfig's docstring documents most of them in groups, e.g. "iterations, samples, elite_fraction: M, n_j, rho")
CONFIG_FLAGS = ("seed", "iterations", "samples", "data_steps", "data_envs", "cac_steps", "cac_steps_per_iteration",
                "policy", "init", "epsilon", "min_ess", "margin", "mc_runs", "eval_steps")
FLAG_HELP = {
    "seed": "seed of data, CEM, CAC and evaluation",
    "iterations": "CE iterations",
    "samples": "policy samples per CE iteration n_j",
    "data_steps": "behaviour steps per data env; the dataset holds data-envs x data-steps transitions",
    "data_envs": "parallel behaviour cars",
    "cac_steps": "CAC env steps (x2 simulations = samples; a multiple of --cac-steps-per-iteration)",
    "cac_steps_per_iteration": "CAC steps between checkpoints",
    "policy": "policy class of both methods: the controller family (5 parameters) or the MLP",
    "init": "initial policy of both methods (default: %(default)s, the cloned behaviour)",
    "epsilon": "uniform mixing of the behaviour policy",
    "min_ess": "CEM rejects samples whose importance-weight ESS fraction is lower (default: %(default)s; 0 = off)",
    "margin": "CEM learns against alpha - margin",
    "mc_runs": "Monte Carlo runs per policy",
    "eval_steps": "steps per Monte Carlo run",
}
FLAG_CHOICES = {"policy": ("controller", "network"), "init": ("clone", "zeros", "network")}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m recipes.vehicle", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/vehicle"), help="output folder (default: %(default)s)")
    add_config_flags(p, VehicleConfig, CONFIG_FLAGS, choices=FLAG_CHOICES, help_overrides=FLAG_HELP)
    p.add_argument("--search-steps", type=int, default=100,
                   help="path length of each candidate of the online gain search; 0 skips the search (default: %(default)s)")
    p.add_argument("--plot-steps", type=int, default=100, help="steps shown in Fig. 9 (default: %(default)s)")
    add_threads_argument(p)
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoints")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def config_from_args(args) -> VehicleConfig:
    return VehicleConfig(**config_kwargs(args, VehicleConfig, CONFIG_FLAGS))


def _stats(mc: dict) -> dict:
    return {"value_mean": float(mc["value_mean"]), "value_se": float(mc["value_se"]),
            "constraint_mean": mc["constraint_mean"].tolist(), "constraint_se": mc["constraint_se"].tolist(),
            "runs": int(mc["value"].shape[0]), "steps": int(mc["value_curve"].shape[1])}


def main(argv: list[str] | None = None) -> dict:
    args = parser().parse_args(argv)
    with limited_threads(args.threads):
        return _main(args)


def _main(args) -> dict:
    if args.plot_steps < 1:
        raise SystemExit("--plot-steps must be >= 1")
    if args.search_steps < 0:
        raise SystemExit("--search-steps must be >= 0 (0 skips the online gain search)")
    config = config_from_args(args)
    out: Path = args.out
    if not args.resume and any((out / m / "checkpoint.pt").is_file() for m in ("cce", "cac")):
        raise FileExistsError(f"{out} already holds a run; pass --resume or choose another --out.")
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress
    started = time.perf_counter()
    timings: dict[str, float] = {}
    try:
        t = time.perf_counter()
        dataset = vehicle_dataset(config, out / "dataset", progress=progress)
        timings["data"] = time.perf_counter() - t
        probe = make_vehicle_env(config, 1)
        population = make_policy(config, probe)
        t = time.perf_counter()
        # the clone is deterministic; it is recomputed on resume (cheap), so both methods start alike
        theta0 = initial_theta(config, population, dataset)
        # the behaviour-cloning baseline: the network fitted to the data (CCE's start when policy="network")
        if config.policy == "network" and config.init == "clone":
            bc_population, bc_theta = population, theta0
        else:
            bc_population = vehicle_policy(probe, hidden=config.hidden, factorized=config.factorized,
                                           temperature=config.temperature, seed=config.seed)
            bc_theta = clone_behaviour(bc_population, dataset, steps=config.clone_steps, seed=config.seed)
        timings["initial_policy"] = time.perf_counter() - t
        t = time.perf_counter()
        cce = run_vehicle_cce(config, out / "cce", dataset=dataset, theta0=theta0, resume=args.resume, progress=progress)
        timings["cce"] = time.perf_counter() - t
        t = time.perf_counter()
        cac = run_vehicle_cac(config, out / "cac", theta0=theta0, resume=args.resume, progress=progress)
        timings["cac"] = time.perf_counter() - t
    except KeyboardInterrupt:
        print(f"\ninterrupted: the run in {out} resumes from its last finished iteration with --resume", file=sys.stderr)
        raise SystemExit(130)

    t = time.perf_counter()
    search = None
    if args.search_steps > 0:
        search = controller_gain_search(config, gain_grid(*DEFAULT_GAIN_GRID), steps=args.search_steps)
    timings["online_search"] = time.perf_counter() - t
    t = time.perf_counter()
    behaviour = make_behaviour(config, probe)
    actors = {"Off-Pol-CCE": cce["population"].actor(cce["theta"]), "CAC": cac["population"].actor(cac["theta"]),
              "behaviour cloning": bc_population.actor(bc_theta), "behaviour": behaviour.actor(),
              "noiseless controller": noiseless(behaviour).actor()}
    if search is not None and search["best"] is not None:
        best = SteeringControllerBehaviour.from_env(probe, gains=search["best_gains"])
        actors[ONLINE] = noiseless(best).actor()
    mc = {name: monte_carlo(config, actor) for name, actor in actors.items()}
    timings["evaluation"] = time.perf_counter() - t

    # ---- figures and tables
    alpha = float(probe.thresholds[0])
    h = min(args.plot_steps, config.eval_steps)
    steps = list(range(1, h + 1))
    value_curves = {n: (r["value_curve"][:, :h].mean(0).numpy(), _se(r["value_curve"][:, :h]).numpy()) for n, r in mc.items()}
    cost_curves = {n: (r["constraint_curve"][:, :h, 0].mean(0).numpy(), _se(r["constraint_curve"][:, :h, 0]).numpy())
                   for n, r in mc.items()}
    # the learned policies, the noiseless controller and the online reference end within ~0.1 of
    # each other: a zoomed copy of the V panel makes their order readable
    near = [float(r["value_mean"]) for n, r in mc.items() if n in ("Off-Pol-CCE", "CAC", "noiseless controller", ONLINE)]
    zoom = (min(near) - 0.05, max(near) + 0.03)
    plot_curves(out / "fig9_value_constraint.png", [
        {"ylabel": "V^beta (discounted reward so far)", "curves": value_curves, "x": steps},
        {"ylabel": "V^beta, zoomed on the best policies", "curves": value_curves, "x": steps, "ylim": zoom},
        {"ylabel": "G^beta (discounted cost so far)", "curves": cost_curves, "hlines": {"alpha_1": alpha}, "x": steps},
    ], xlabel="decision step", title=f"Straight-path vehicle: {config.mc_runs} Monte Carlo runs, gamma {probe.gamma}",
        styles={**STYLES, "Off-Pol-CCE": {**STYLES["Off-Pol-CCE"], **method_style(config.evaluator)}}, legend="below")
    paths = {n: [(r["x"][i, : h + 1].numpy(), r["y"][i, : h + 1].numpy())
                 for i in range(min(TRAJECTORIES_PER_POLICY, r["x"].shape[0]))] for n, r in mc.items()}
    plot_trajectories(out / "fig9_trajectories.png", paths,
                      title=f"Straight-path vehicle: first {h} steps of {TRAJECTORIES_PER_POLICY} runs per policy")
    rows = [{"method": "Off-Pol-CCE", **r} for r in cce["history"]] + [{"method": "CAC", **r} for r in cac["history"]]
    write_rows_csv(rows, out / "metrics.csv")
    with open(out / "curves.csv", "w", newline="") as f:
        w = csv.writer(f)
        names = list(mc)
        w.writerow(["step"] + [f"{n}_{q}" for n in names for q in ("value", "value_se", "constraint", "constraint_se")])
        for i in range(config.eval_steps):
            w.writerow([i + 1] + [float(v) for n in names for v in (
                mc[n]["value_curve"][:, i].mean(), _se(mc[n]["value_curve"][:, i]),
                mc[n]["constraint_curve"][:, i, 0].mean(), _se(mc[n]["constraint_curve"][:, i, 0]))])

    wall = time.perf_counter() - started
    summary = {
        "config": config.to_dict(),
        "env": probe.config,
        "thresholds": probe.thresholds.tolist(),
        "gamma": probe.gamma,
        "monte_carlo": {n: _stats(r) for n, r in mc.items()},
        "online_upper_bound": _online(search, mc.get(ONLINE)),
        "feasible": {n: bool(r["constraint_mean"][0] <= alpha) for n, r in mc.items()},
        "samples_used": {"Off-Pol-CCE": cce["samples_used"], "CAC": cac["samples_used"],
                         **({ONLINE: search["env_steps"]} if ONLINE in mc else {})},
        "iterations": {"Off-Pol-CCE": cce["iterations"], "CAC": cac["iterations"]},
        "final_estimates": {"Off-Pol-CCE": _last(cce["history"]), "CAC": _last(cac["history"])},
        "training_seconds": {"Off-Pol-CCE": cce["wall_seconds"], "CAC": cac["wall_seconds"]},
        "stage_seconds": timings,
        "wall_seconds": wall,
        "resumed": bool(args.resume),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    report(summary, out)
    return summary


def _online(search: dict | None, mc: dict | None) -> dict | None:
    """What the online gain search reached (not offline: it drove the env with every candidate)."""
    if search is None:
        return None
    return {"method": "search over the controller's gains (k_y, k_psi, k_r) with the env as the oracle: "
                      "online, not offline", "grid": [list(g) for g in DEFAULT_GAIN_GRID],
            "candidates": int(search["value"].shape[0]), "env_steps": search["env_steps"],
            "best_gains": search["best_gains"],
            "value_mean": None if mc is None else float(mc["value_mean"]),
            "constraint_mean": None if mc is None else mc["constraint_mean"].tolist()}


def _se(t: torch.Tensor) -> torch.Tensor:
    return mean_and_standard_error(t)[1]


def _last(history: list[dict]) -> dict:
    if not history:
        return {}
    return {k: v for k, v in history[-1].items() if k.startswith("estimated_")}


def report(summary: dict, out: Path) -> None:
    """Print the headline numbers."""
    alpha = summary["thresholds"][0]
    print(f"[vehicle] Monte Carlo from the start state ({summary['config']['mc_runs']} runs x "
          f"{summary['config']['eval_steps']} steps, gamma {summary['gamma']}, alpha_1 = {alpha}):")
    for name, s in summary["monte_carlo"].items():
        used = summary["samples_used"].get(name)
        tail = f", {used} samples" if used is not None else ""
        if name == ONLINE:
            tail = f", online: {used} env steps, gains {summary['online_upper_bound']['best_gains']}"
        print(f"  {name:21s} V = {s['value_mean']:8.4f} +- {fmt_se(s['value_se'])}   "
              f"G = {s['constraint_mean'][0]:.4f} +- {fmt_se(s['constraint_se'][0])}{tail}")
    print(f"  wall time {summary['wall_seconds']:.1f} s "
          f"({', '.join(f'{k} {v:.1f} s' for k, v in summary['stage_seconds'].items())}); outputs in {out}")
