"""CAC vs Off-Pol-CCE vs value iteration on the Random MDP (the paper's Fig. 8).

    python -m recipes.random_mdp_comparison --out runs/random_mdp_comparison

Learns a policy with Off-Pol-CCE (from one uniform-behaviour dataset, via run_finite_cce, in
out/cce) and with the constrained actor-critic baseline (CAC, on-line, in out/cac), computes
the full-model baselines (value iteration "MDPT" on the cost-to-go, "MDPT_MinConstr" and
"MDPT_MaxConstr" on the constraint cost, and the exact LP optimum), then rolls every final
policy out for 100 decision steps on 50 sample paths from beta (state 0) and writes

  fig8a_cost_to_go.png         mean discounted cost-to-go accumulated up to each step
                               (CAC, Off-Pol-CCE, MDPT), +-1 SE band;
  fig8b_constraint_return.png  the same for the constraint return, with MinConstr/MaxConstr;
  metrics.csv                  per step and method: value_mean, value_se, constraint_mean,
                               constraint_se (Monte Carlo over the paths);
  summary.json                 per method: exact V and G from beta, the Monte Carlo values at
                               the last step, samples consumed, wall time; the LP optimum.

The objective is a cost-to-go (minimised). The threshold: the paper's alpha = 100 never binds,
since |G| <= max|c| / (1 - gamma) <= 10 at gamma 0.9 (and on our seed-0 draw even alpha = 0
does not bind: the LP optimum equals the unconstrained one, -1.074); every method therefore
solves an unconstrained problem here, and --alpha lets you pick a binding level (e.g. -0.5).

Our choices (the paper does not give them): both learners restart from beta every 20 steps
(--data-horizon, --cac-horizon): with long trajectories the products of importance ratios,
and ETD's follow-on trace, blow up (measured, 20 trajectories of 1000 steps, 100 iterations:
effective sample size < 1, CCE overfits its estimate, estimated V -1.07 but exact -0.02), and
CAC's critic at the start state learns only when a copy revisits it. CAC's final policy is the
state-wise mean of its R replicas' policy tables (every replica's exact V and G is in the summary too). CCE's
samples are its dataset size; CAC's are env steps across both simulations and all replicas.

Measured at the defaults (seed 0, 2 busy CPU cores, about 3 minutes): exact V from state 0 of
MDPT -1.074 (= LP), Off-Pol-CCE -0.252 (20k samples), CAC 0.033 (800k samples; uniform
policy 0.266); G: MinConstr -1.785, MaxConstr 1.040, the learned ones near 0. CAC's SPSA over
the 1000 tabular logits barely moves past its first gains in this budget (its step sizes were
tuned on 10-state problems; --cac-actor-scale 0.5 or 3 and --cac-horizon 30 did no better).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

import torch

import safe_cce_envs as envs
from safe_cce.baselines.full_model import full_model_baselines
from safe_cce.utils.flags import add_config_flags, config_kwargs
from safe_cce.modules.rollouts import mean_and_standard_error, rollout_returns, table_actor
from safe_cce.utils.formatting import fmt_se
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.pipelines.config import FiniteCCEConfig
from safe_cce.pipelines.finite_cac import FiniteCACConfig, train_finite_cac
from safe_cce.pipelines.finite_cce import run_finite_cce
from safe_cce.utils.plotting import method_style, plot_curves
from safe_cce.pipelines.checks import CheckedArgumentParser
from safe_cce.prediction import METHODS as OFF_POLICY_METHODS
from safe_cce.utils.threads import add_threads_argument, limited_threads

CCE_NAME, CAC_NAME = "Off-Pol-CCE", "CAC"
METHODS = (CAC_NAME, CCE_NAME, "MDPT", "MDPT_MinConstr", "MDPT_MaxConstr")


# the FiniteCCEConfig fields taken as flags (safe_cce.utils.flags; --cce-iterations is its iterations)
CCE_FLAGS = ("samples", "elite_fraction", "evaluator", "data_steps", "data_envs", "data_horizon")
CCE_DEFAULTS = dict(samples=100, elite_fraction=0.1, evaluator="etd-lstd", data_steps=1000, data_envs=20,
                    data_horizon=20)
FLAG_HELP = {"samples": "CE policy samples per iteration n_j", "elite_fraction": "rho",
             "evaluator": "off-policy evaluator inside CCE", "data_steps": "behaviour transitions per env copy",
             "data_envs": "behaviour env copies", "data_horizon": "behaviour trajectory length before a restart from beta"}


def build_parser() -> argparse.ArgumentParser:
    p = CheckedArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    a = p.add_argument
    a("--out", type=Path, default=Path("runs/random_mdp_comparison"), help="output folder (default: %(default)s)")
    a("--seed", type=int, default=0, help="seed of data, CEM, CAC and the evaluation paths; the model is "
      "always the seed-0 draw (default: %(default)s)")
    a("--alpha", type=float, default=100.0, help="constraint threshold (default: %(default)s, the paper's; it "
      "never binds here)")
    a("--gamma", type=float, default=0.9, help="discount (default: %(default)s)")
    a("--cce-iterations", type=int, default=30, help="CE iterations (default: %(default)s)")
    add_config_flags(p, FiniteCCEConfig, CCE_FLAGS, defaults=CCE_DEFAULTS, choices={"evaluator": OFF_POLICY_METHODS},
                     help_overrides=FLAG_HELP)
    a("--cac-steps", type=int, default=100_000, help="CAC steps of every env copy (default: %(default)s)")
    a("--cac-replicas", type=int, default=4, help="CAC replicas R (env batch 2R) (default: %(default)s)")
    a("--cac-horizon", type=int, default=20, help="CAC restarts each copy from beta after this many steps "
      "(default: %(default)s)")
    a("--cac-actor-scale", type=float, default=15.0, help="CAC actor step b(n) = scale (1e4/(1e4+n))^0.7 "
      "(default: %(default)s, the class default)")
    a("--cac-actor-every", type=int, default=100, help="CAC env steps between actor moves (default: %(default)s)")
    a("--cac-checkpoint-every", type=int, default=10_000, help="CAC steps between checkpoints (default: %(default)s)")
    a("--eval-paths", type=int, default=50, help="Monte Carlo sample paths (default: %(default)s, the paper's)")
    a("--eval-steps", type=int, default=100, help="decision steps per path (default: %(default)s, the paper's)")
    a("--resume", action="store_true", help="continue the runs in --out from their checkpoints")
    a("--no-progress", action="store_true", help="no progress bars")
    add_threads_argument(p)
    return p


def env_kwargs(args) -> dict:
    return {"initial_state": 0, "alpha": [args.alpha], "gamma": args.gamma}


# ---------------------------------------------------------------------------- CCE
def cce_config(args) -> FiniteCCEConfig:
    return FiniteCCEConfig(
        benchmark="random_mdp", env_kwargs=env_kwargs(args), seed=args.seed, iterations=args.cce_iterations,
        **config_kwargs(args, FiniteCCEConfig, CCE_FLAGS),
    )


# ---------------------------------------------------------------------------- CAC
def cac_config(args) -> FiniteCACConfig:
    """The CAC run: the one CAC pipeline (:func:`~safe_cce.pipelines.finite_cac.run_finite_cac`) at this figure's
    settings. One trainer iteration is ``--cac-checkpoint-every`` env steps (a checkpoint each), the last one
    shorter so that ``--cac-steps`` is honoured exactly; every copy restarts from beta after ``--cac-horizon``."""
    return FiniteCACConfig(
        benchmark="random_mdp", env_kwargs={**env_kwargs(args), "horizon": args.cac_horizon, "env_seed": args.seed},
        seed=args.seed, steps_per_iteration=max(1, args.cac_checkpoint_every), total_steps=args.cac_steps,
        replicas=args.cac_replicas, actor_every=args.cac_actor_every, actor_scale=args.cac_actor_scale,
    )


def run_cac(args, out: Path) -> dict:
    """Train (or resume) CAC into ``out`` with :func:`~safe_cce.pipelines.finite_cac.train_finite_cac`.

    Returns its summary with ``"probs"``: the learned policy (the mean of the replicas' tables, the
    pipeline's one convention) in float64.
    """
    run = train_finite_cac(cac_config(args), out, resume=args.resume, progress=not args.no_progress)
    return {**run["summary"], "probs": run["policy"]}


# ---------------------------------------------------------------------------- evaluation
def _write_csv(rows: list[dict], path: Path) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def mc_curves(probs: torch.Tensor, args) -> dict[str, torch.Tensor]:
    """Mean and standard error over ``--eval-paths`` paths of the cumulative discounted curves (NaN for one path)."""
    env = envs.make("random_mdp", **env_kwargs(args), batch_size=[args.eval_paths], horizon=args.eval_steps,
                    env_seed=args.seed + 1)
    td = rollout_returns(env, table_actor(probs.float()), args.eval_steps, seed=args.seed + 1)
    (v_mean, v_se), (g_mean, g_se) = (mean_and_standard_error(td[k]) for k in ("value_curve", "constraint_curve"))
    return {"value_mean": v_mean, "value_se": v_se, "constraint_mean": g_mean, "constraint_se": g_se}


def _panel(curves: dict, methods, key: str, ylabel: str, hlines: dict) -> dict:
    x = list(range(1, len(next(iter(curves.values()))[f"{key}_mean"]) + 1))
    sl = (lambda t: t) if key == "value" else (lambda t: t[:, 0])
    return {"ylabel": ylabel, "x": x, "hlines": hlines,
            "curves": {m: (sl(curves[m][f"{key}_mean"]).numpy(), sl(curves[m][f"{key}_se"]).numpy()) for m in methods}}


def main(argv: list[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    with limited_threads(args.threads):
        return _run(args)


def _run(args) -> dict:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    t_total = time.perf_counter()
    try:
        cce = run_finite_cce(cce_config(args), out / "cce", resume=args.resume, progress=not args.no_progress)
        cac = run_cac(args, out / "cac")
    except KeyboardInterrupt:
        print(f"\ninterrupted: the runs in {out} resume from their last checkpoints with --resume", file=sys.stderr)
        raise SystemExit(130)

    t_eval = time.perf_counter()
    env = envs.make("random_mdp", **env_kwargs(args))
    model = env.model.to(dtype=torch.float64)
    t0 = time.perf_counter()
    base = full_model_baselines(model, [args.alpha])
    base_wall = time.perf_counter() - t0
    policies = {CAC_NAME: cac["probs"], CCE_NAME: torch.load(out / "cce" / "final_policy.pt")["probs"].double(),
                **{m: base[m]["policy"] for m in ("MDPT", "MDPT_MinConstr", "MDPT_MaxConstr")}}
    curves = {m: mc_curves(p, args) for m, p in policies.items()}

    rows = []
    K = model.num_constraints
    for m in METHODS:
        c = curves[m]
        for h in range(args.eval_steps):
            row = {"step": h + 1, "method": m, "value_mean": float(c["value_mean"][h]), "value_se": float(c["value_se"][h]),
                   "constraint_mean": float(c["constraint_mean"][h, 0]), "constraint_se": float(c["constraint_se"][h, 0])}
            for k in range(1, K):
                row[f"constraint_{k}_mean"] = float(c["constraint_mean"][h, k])
                row[f"constraint_{k}_se"] = float(c["constraint_se"][h, k])
            rows.append(row)
    _write_csv(rows, out / "metrics.csv")

    lp = base["LP"]
    unconstrained = base["MDPT"]["value"]
    binds = bool(lp["feasible"] and abs(lp["lp_value"] - unconstrained) > 1e-6)
    samples = {CCE_NAME: cce["dataset_transitions"], CAC_NAME: cac["env_steps"]}
    walls = {CCE_NAME: cce["wall_seconds"], CAC_NAME: cac["wall_seconds"]}
    methods = {}
    for m in METHODS:
        ev = evaluate_policy(model, policies[m])
        c = curves[m]
        methods[m] = {
            "exact_value": float(ev["value"]), "exact_constraint": ev["constraint"].tolist(),
            "feasible": bool((ev["constraint"] <= args.alpha + 1e-9).all()),
            "mc_value": float(c["value_mean"][-1]), "mc_value_se": float(c["value_se"][-1]),
            "mc_constraint": c["constraint_mean"][-1].tolist(), "mc_constraint_se": c["constraint_se"][-1].tolist(),
            "samples": samples.get(m), "wall_seconds": walls.get(m, base_wall),
        }
    methods[CAC_NAME].update({"estimated_value": cac["estimated_value"],
                              "estimated_constraint": cac["estimated_constraint"],
                              "steps_per_copy": cac["steps_per_copy"], "replica_exact_value": cac["replica_exact_values"],
                              "replica_exact_constraint": cac["replica_exact_constraints"],
                              "multiplier": cac["replica_multipliers"]})
    cce_rows = []
    if (out / "cce" / "metrics.csv").is_file():
        with open(out / "cce" / "metrics.csv") as f:
            cce_rows = list(csv.DictReader(f))
    last = cce_rows[-1] if cce_rows else {}
    methods[CCE_NAME].update({"estimated_value": float(last.get("estimated_value", math.nan)),
                              "estimated_constraint": [float(last.get(f"estimated_constraint_{k}", math.nan))
                                                       for k in range(K)],
                              "iterations": cce["iterations"]})
    summary = {
        "benchmark": "random_mdp", "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "alpha": args.alpha, "gamma": model.gamma, "initial_state": 0, "maximize": model.maximize,
        "constraint_binds": binds,
        "note": (f"alpha = {args.alpha} does not bind: the LP optimum equals the unconstrained optimum; |G| <= "
                 f"max|c|/(1-gamma) = {float(model.cost.abs().max()) / (1 - model.gamma):.2f}") if not binds else
                f"alpha = {args.alpha} binds: LP optimum {lp['lp_value']:.4f} vs unconstrained {unconstrained:.4f}",
        "lp": {"status": lp["status"], "value": lp["lp_value"], "constraint": lp["constraint"].tolist()},
        "methods": methods,
        "eval": {"paths": args.eval_paths, "steps": args.eval_steps},
        # training time accumulated over resumes, plus this call's baselines and evaluation
        "wall_seconds_total": cce["wall_seconds"] + cac["wall_seconds"] + time.perf_counter() - t_eval,
        "wall_seconds_this_call": time.perf_counter() - t_total,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))

    lp_line = {"LP optimum (exact)": lp["lp_value"]} if lp["feasible"] else {}
    styles = {CCE_NAME: method_style(args.evaluator)}  # Off-Pol-CCE in its evaluator's colour
    plot_curves(out / "fig8a_cost_to_go.png",
                [_panel(curves, (CAC_NAME, CCE_NAME, "MDPT"), "value", "cost-to-go up to step h (lower: better)", lp_line)],
                xlabel="decision step h", styles=styles,
                title=f"Fig. 8(a): cost-to-go, {args.eval_paths} paths from s0")
    lo = min(float(curves[m]["constraint_mean"][:, 0].min()) for m in METHODS)
    hi = max(float(curves[m]["constraint_mean"][:, 0].max()) for m in METHODS)
    span = max(hi - lo, 1e-9)
    alpha_line = {"threshold alpha": args.alpha} if lo - span <= args.alpha <= hi + span else {}
    plot_curves(out / "fig8b_constraint_return.png",
                [_panel(curves, METHODS, "constraint", "constraint return up to step h", alpha_line)],
                xlabel="decision step h", styles=styles,
                title=f"Fig. 8(b): constraint return (alpha = {args.alpha:g}{'' if alpha_line else ', off chart'})")
    report(summary, out)
    return summary


def report(summary: dict, out: Path) -> None:
    print(f"Random MDP, alpha = {summary['alpha']:g} ({summary['note']}); LP optimum V* = {summary['lp']['value']:.4f}")
    print(f"{'method':16s} {'exact V':>9s} {'MC V@H':>16s} {'exact G':>9s} {'MC G@H':>16s} {'samples':>9s} {'wall s':>7s}")
    for m, r in summary["methods"].items():
        samples = "model" if r["samples"] is None else str(r["samples"])
        print(f"{m:16s} {r['exact_value']:9.4f} {r['mc_value']:9.4f}+-{fmt_se(r['mc_value_se'], '.3f')} "
              f"{r['exact_constraint'][0]:9.4f} {r['mc_constraint'][0]:9.4f}+-{fmt_se(r['mc_constraint_se'][0], '.3f')} "
              f"{samples:>9s} {r['wall_seconds']:7.1f}")
    print(f"wall time {summary['wall_seconds_total']:.1f} s (training over all resumes + evaluation; this call "
          f"{summary['wall_seconds_this_call']:.1f} s); figures, metrics.csv and summary.json in {out}")
