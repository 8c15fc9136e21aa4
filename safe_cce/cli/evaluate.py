"""``safe-cce evaluate``: a saved policy, exactly on finite benchmarks, else by Monte Carlo."""
from __future__ import annotations

import json

from safe_cce.cli.common import add_env_arg, check_benchmark, env_args, fmt

HELP = "evaluate a saved policy (exact on finite benchmarks, else Monte Carlo)"


def add_parser(sub) -> None:
    p = sub.add_parser("evaluate", help=HELP, description="Evaluate a policy file: final_policy.pt (a dict with a "
                       "[S, A] 'probs' table and its training config), a run folder holding one, a bare [S, A] "
                       "tensor, or a dict with an 'actor' module. Prints V, G and the LP optimum; Monte Carlo "
                       "returns (mean +- one standard error over the paths) with --monte-carlo or on the vehicle.")
    p.add_argument("policy", metavar="POLICY", help="policy file, or a run folder (its final_policy.pt)")
    p.add_argument("--benchmark", default=None, help="benchmark (default: the one the policy was trained on), or a "
                   "model file FILE.npz / FILE.pt of a finite CMDP to evaluate the policy's table on")
    add_env_arg(p)
    p.add_argument("--monte-carlo", action="store_true", help="also estimate V and G by batched rollouts")
    p.add_argument("--episodes", type=int, default=100, help="Monte Carlo paths (default: %(default)s)")
    p.add_argument("--steps", type=int, default=None, help="steps per path (default: the horizon, or until "
                   "gamma^t < 1e-6 on finite benchmarks)")
    p.add_argument("--seed", type=int, default=None, help="Monte Carlo seed (default: 0, or the vehicle recipe's seed)")
    p.add_argument("--json", action="store_true", help="print the result as JSON only (no text report)")
    p.set_defaults(handler=run, validate=validate)


def _pm(mean, sem, episodes: int) -> str:
    """``mean +- sem``; one path has no standard error, so only the mean is shown."""
    return fmt(mean) if episodes < 2 else f"{fmt(mean)} +- {fmt(sem, 2)}"


def validate(args) -> None:
    """The torch-free checks, before anything is imported."""
    None if args.benchmark is None else check_benchmark(args.benchmark)


def run(args) -> dict:
    if args.benchmark is not None:
        check_benchmark(args.benchmark)  # before torch is imported
    from safe_cce.pipelines.checks import check_rollout_memory
    from safe_cce.pipelines.policy_evaluation import evaluate_policy_file
    from safe_cce.vehicle.pipeline import vehicle_policy_monte_carlo

    if args.monte_carlo or args.benchmark == "vehicle":
        check_rollout_memory(args.episodes, args.steps)
    r = evaluate_policy_file(args.policy, benchmark=args.benchmark, env_kwargs=env_args(args.env_arg),
                             monte_carlo=args.monte_carlo, episodes=args.episodes, steps=args.steps, seed=args.seed,
                             vehicle_monte_carlo=vehicle_policy_monte_carlo)
    if args.json:
        print(json.dumps(r, indent=2, default=str))
        return r
    if r.get("own_env"):
        print(f"policy {r['policy']} on {r['benchmark']}, an env of your own (alpha {fmt(r['thresholds'])}, "
              f"gamma {fmt(r['gamma'])})")
        print(f"  data:         {r['claim']}")
        print("  not evaluated here: this command cannot build your env. In Python: theta = torch.load(FILE, "
              "weights_only=False)['theta']; safe_cce.pipelines.episode_returns(your batched env, "
              "population.actor(theta), gamma=..., steps=...)")
        if args.monte_carlo:
            print("  --monte-carlo: not run, for the same reason (it needs the env); for a finite env of your own, "
                  "pass its exact model as --benchmark FILE.npz")
        return r
    kwargs = r.get("env_kwargs") or {}
    label = " (recipes.vehicle)" if r.get("algorithm") == "recipes.vehicle" else ""
    print(f"policy {r['policy']}{label} on {r['benchmark']} {kwargs if kwargs else ''}".rstrip())
    alpha = r.get("thresholds")
    if "certificate" in r:  # what the data said of it when it was trained, beside the exact check below
        from safe_cce.certification import describe_certificate

        print(f"  data:         {describe_certificate(r['certificate'])}")
    elif "claim" in r:  # run_offline_cce's run, on the exact model of its env
        print(f"  data:         {r['claim']}")
    if "value" in r:
        sense = "max" if r["maximize"] else "min"
        print(f"  exact:        V = {fmt(r['value'])}   G = {fmt(r['constraint'])}   (alpha {fmt(alpha)}, feasible: "
              f"{fmt(r['feasible'])})")
        print(f"  LP optimum:   V* = {fmt(r['lp_value'])}   G* = {fmt(r['lp_constraint'])}   ({r['lp_status']}, "
              f"{sense}imise)   gap V - V* = {fmt(r['optimality_gap'])}")
        print(f"  unconstrained optimum: V = {fmt(r['unconstrained_value'])}")
    mc = r.get("monte_carlo")
    if mc is not None:
        start = f" from the start state {fmt(mc['start_state'], 3)}" if "start_state" in mc else ""
        tail = f"   (alpha {fmt(alpha)})" if alpha is not None else ""
        n = mc["episodes"]
        sem = ("   (+-: one standard error of the mean)" if n >= 2 else
               "   (one path: no standard error; it needs --episodes 2 or more)")
        print(f"  Monte Carlo{start} ({n} paths x {mc['steps']} steps, seed {mc['seed']}): "
              f"V = {_pm(mc['value'], mc['value_sem'], n)}   G = {_pm(mc['constraint'], mc['constraint_sem'], n)}"
              f"{tail}{sem}")
        if "value" not in r:
            print("  LP optimum:   n/a (this benchmark has no finite model)")
    return r
