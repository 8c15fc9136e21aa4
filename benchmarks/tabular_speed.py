"""Seconds per evaluator call for N policies on the chain walk: TabularEvaluator vs closed-form ETD.

    python benchmarks/tabular_speed.py            # N = 200, T = 10^4, 10^5, 10^6

For each dataset size T (uniform behaviour, 10-step paths) it times the tabular evaluator
(certainty equivalence with its standard error; building its statistics is timed apart, it is a
one-off pass) and ETD-LSTD (up to --etd-max; its dense one-hot features cost 2 * T * S * 8 bytes)
on the same N random softmax policies, alternating 1 thread and torch's default threads call by
call (A B A B ...), and prints the median seconds of --repeats calls of each.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

import safe_cce_envs as envs
from safe_cce.data.dataset import UniformBehaviour, collect
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction import OffPolicyEvaluator, TabularEvaluator, TabularStatistics


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def alternate(fn, repeats: int, default_threads: int) -> dict[int, float]:
    """Median seconds of ``fn`` at 1 thread and at the default, the two interleaved."""
    times: dict[int, list[float]] = {1: [], default_threads: []}
    fn()  # warm-up
    for _ in range(repeats):
        for n in (1, default_threads):
            torch.set_num_threads(n)
            times[n].append(timed(fn))
    torch.set_num_threads(default_threads)
    return {n: statistics.median(t) for n, t in times.items()}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policies", type=int, default=200, help="N (default: %(default)s)")
    p.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000], help="T (default: %(default)s)")
    p.add_argument("--etd-max", type=int, default=100_000, help="largest T for ETD-LSTD (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per setting (default: %(default)s)")
    args = p.parse_args(argv)
    default_threads = torch.get_num_threads()
    S = 450
    pop = SoftmaxPopulation(OneHotFeatures(S), 2)
    theta = torch.randn(args.policies, pop.param_dim, generator=torch.Generator().manual_seed(0))
    print(f"chain walk, N = {args.policies} policies, threads: 1 and default {default_threads} (medians of "
          f"{args.repeats} alternated calls)")
    for T in args.sizes:
        env = envs.ChainWalk(batch_size=[T // 10], horizon=10, seed=0)
        data = collect(env, UniformBehaviour(2), 10, seed=0)
        build = timed(lambda: TabularStatistics.from_dataset(data, S, 2))
        stats = TabularStatistics.from_dataset(data, S, 2)
        tab = TabularEvaluator(stats, pop, gamma=env.gamma, initial=env.model.initial)
        t_tab = alternate(lambda: tab(theta), args.repeats, default_threads)
        line = (f"T = {T:>9,}: tabular {t_tab[1]:.3f} s (1 thread) / {t_tab[default_threads]:.3f} s (default); "
                f"statistics built once in {build:.2f} s ({stats.index.numel()} distinct triples)")
        if T <= args.etd_max:
            etd = OffPolicyEvaluator(data, pop, OneHotFeatures(S), gamma=env.gamma,
                                     initial_features=env.model.initial.double(), method="etd-lstd", ridge=1e-6)
            t_etd = alternate(lambda: etd(theta), args.repeats, default_threads)
            line += (f"; ETD-LSTD {t_etd[1]:.3f} s / {t_etd[default_threads]:.3f} s "
                     f"(tabular {t_etd[1] / t_tab[1]:.0f}x / {t_etd[default_threads] / t_tab[default_threads]:.0f}x faster)")
        else:
            line += f"; ETD-LSTD skipped (T > --etd-max; its features alone take {2 * T * S * 8 / 2**30:.1f} GiB)"
        print(line, flush=True)


if __name__ == "__main__":
    main()
