"""Seconds per call of the tabular evaluator with and without a confidence bound, for N policies.

    python benchmarks/bound_speed.py        # chain walk and random MDP, N = 400

The pessimistic evaluations (``bound="certificate"``: the held-out test and the certified
search; ``"bernstein"``: the same test valid at every count; ``"robust"``: valid for every policy at
once) beside the plain certainty-equivalence
call (which already computes the delta-method std), on the recipes' data sizes, alternating
1 thread and torch's default threads call by call (A B A B ...); prints medians and the ratio
to the plain call at the same thread count.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

import safe_cce_envs as envs
from safe_cce.data import UniformBehaviour, collect
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction import TabularEvaluator, TabularStatistics

BOUNDS = (None, "certificate", "bernstein", "robust")


def _median_seconds(fns: dict, repeats: int, default_threads: int) -> dict:
    """``{(name, threads): median seconds}``, every (name, threads) pair interleaved."""
    times = {(k, n): [] for k in fns for n in (1, default_threads)}
    for fn in fns.values():
        fn()  # warm-up
    for _ in range(repeats):
        for n in (1, default_threads):
            torch.set_num_threads(n)
            for k, fn in fns.items():
                start = time.perf_counter()
                fn()
                times[(k, n)].append(time.perf_counter() - start)
    torch.set_num_threads(default_threads)
    return {key: statistics.median(t) for key, t in times.items()}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policies", type=int, default=400, help="N (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=5, help="timed calls per setting (default: %(default)s)")
    p.add_argument("--chain-transitions", type=int, default=1_000_000,
                   help="chain-walk data, 10-step paths (default: %(default)s, the recipe's)")
    p.add_argument("--random-transitions", type=int, default=100_000,
                   help="random-MDP data, 20-step paths (default: %(default)s, the recipe's)")
    args = p.parse_args(argv)
    default_threads = torch.get_num_threads()
    cases = {
        "chain walk": (envs.ChainWalk(batch_size=[args.chain_transitions // 10], horizon=10, seed=0), 10),
        "random MDP": (envs.RandomMDP(batch_size=[args.random_transitions // 20], horizon=20), 20),
    }
    print(f"N = {args.policies} policies; threads 1 and default {default_threads}; medians of {args.repeats} "
          "alternated calls")
    for name, (env, steps) in cases.items():
        data = collect(env, UniformBehaviour(env.num_actions), steps, seed=0)
        stats = TabularStatistics.from_dataset(data, env.num_states, env.num_actions)
        pop = SoftmaxPopulation(OneHotFeatures(env.num_states), env.num_actions)
        theta = torch.randn(args.policies, pop.param_dim, generator=torch.Generator().manual_seed(0))
        kw = dict(gamma=env.gamma, initial=env.model.initial.double(), maximize=env.model.maximize)
        fns = {b: (lambda ev: (lambda: ev(theta)))(TabularEvaluator(stats, pop, bound=b, **kw)) for b in BOUNDS}
        med = _median_seconds(fns, args.repeats, default_threads)
        print(f"{name} (S = {env.num_states}, A = {env.num_actions}, T = {len(data)}):")
        for b in BOUNDS:
            cells = [f"{n} thread{'s' if n > 1 else ''}: {med[(b, n)]:.3f} s ({med[(b, n)] / med[(None, n)]:.2f}x)"
                     for n in (1, default_threads)]
            print(f"  {b or 'plain':12s} " + "   ".join(cells))


if __name__ == "__main__":
    main()
