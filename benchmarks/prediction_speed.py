"""Speed of the batched off-policy evaluators (a measurement, not a test).

    python benchmarks/prediction_speed.py [--policies 64] [--steps 20000] [--loop-policies 8]

Workload: a behaviour dataset of ``--steps`` transitions of the 450-state chain walk under the
uniform policy, tabular (one-hot) value and policy features, ``--policies`` random softmax
target policies. For each evaluator (incremental ETD, closed-form ETD, incremental PTD,
closed-form PTD) it times one batched call over all N policies and the same evaluator
called once per policy (on ``--loop-policies`` of them, scaled to N), and prints one JSON line.
"""
from __future__ import annotations

import argparse
import json
import time

import torch

import envs
from safe_cce.data import UniformBehaviour, collect
from safe_cce.features import OneHotFeatures
from safe_cce.policies import SoftmaxPopulation
from safe_cce.prediction.evaluators import METHODS, OffPolicyEvaluator


def _time(fn, repeats: int = 1) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policies", type=int, default=64, help="population size N (default: %(default)s)")
    p.add_argument("--steps", type=int, default=20_000, help="transitions T (default: %(default)s)")
    p.add_argument("--loop-policies", type=int, default=8,
                   help="policies timed one by one; the loop time is scaled to N (default: %(default)s)")
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    env = envs.make("chain_walk", batch_size=[1], horizon=args.steps)
    dataset = collect(env, UniformBehaviour(env.num_actions), args.steps, seed=args.seed)
    S = env.num_states
    pop = SoftmaxPopulation(OneHotFeatures(S), env.num_actions)
    feats = OneHotFeatures(S)
    initial = env.model.initial.double() @ feats.features(torch.arange(S)).double()
    theta = 0.5 * torch.randn(args.policies, pop.param_dim, generator=torch.Generator().manual_seed(args.seed))
    result = {"policies": args.policies, "transitions": args.steps, "features": S, "torch_threads": torch.get_num_threads()}
    for method in args.methods:
        ev = OffPolicyEvaluator(dataset, pop, feats, gamma=env.gamma, initial_features=initial, method=method)
        batched = _time(lambda: ev(theta))
        k = min(args.loop_policies, args.policies)
        loop = _time(lambda: [ev(theta[i : i + 1]) for i in range(k)]) * args.policies / k
        result[method] = {
            "batched_seconds": round(batched, 4),
            "per_policy_loop_seconds": round(loop, 4),
            "speedup": round(loop / batched, 2),
            "policy_transitions_per_second": round(args.policies * args.steps / batched),
        }
    if "etd" in result and "etd-lstd" in result:
        result["closed_form_etd_speedup_over_incremental"] = round(
            result["etd"]["batched_seconds"] / result["etd-lstd"]["batched_seconds"], 2)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
