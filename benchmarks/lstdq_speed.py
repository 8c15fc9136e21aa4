"""Seconds per LSTDQEvaluator call: 64 policies in one batched call against a loop of 64 one-policy calls.

    python -m benchmarks.lstdq_speed                 # both settings, 1 and default threads
    python -m benchmarks.lstdq_speed --repeats 5
    python -m benchmarks.lstdq_speed --profile       # also torch.profiler's top operators per call

Two settings, each with seeded synthetic data of uniform-behaviour episodes (10% end per step):

* ``tabular``: 16 states, 4 actions, 50,000 transitions, one-hot state features (``d = 64``;
  repeated transitions merge, so a call costs the same for any T).
* ``continuous``: 4-d observations, 2 actions, 20,000 transitions, all monomials of degree <= 2
  of the observation (``F = 15``, ``d = 30``): every transition distinct.

Each call returns the estimates, their bootstrap std and the attainable flag. The batched call and
the loop alternate (A B A B), at 1 thread and at torch's default, and the medians of
``--repeats`` calls are printed with their ratio, after the exact form each setting's calls take
(the tabular one solves a 16 x 16 state-level system per policy and sums its bootstrap per
(pair, next state); the continuous one a 30 x 30 LU, its bootstrap per trajectory).
"""
from __future__ import annotations

import argparse
import itertools
import statistics
import time

import torch
from tensordict import TensorDict

from safe_cce.modules.features import OneHotFeatures, PolynomialFeatures, StateFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction import LSTDQEvaluator


class Monomials(StateFeatures):
    """All monomials of degree <= 2 of a ``[-1, 1]`` box observation (cross terms too)."""

    def __init__(self, dim: int):
        super().__init__()
        self.terms = [c for k in range(3) for c in itertools.combinations_with_replacement(range(dim), k)]
        self.dim = len(self.terms)

    def features(self, obs):
        return torch.stack([torch.ones_like(obs[..., 0])] + [obs[..., list(c)].prod(-1) for c in self.terms[1:]], -1)


def synthetic(kind: str, T: int, seed: int = 0) -> tuple[TensorDict, SoftmaxPopulation, StateFeatures]:
    g = torch.Generator().manual_seed(seed)
    A = 4 if kind == "tabular" else 2
    if kind == "tabular":
        obs = torch.randint(16, (T + 1,), generator=g)
        feats = OneHotFeatures(16)
        pop = SoftmaxPopulation(feats, A)
    else:
        obs = torch.rand(T + 1, 4, generator=g) * 2 - 1
        feats = Monomials(4)
        pop = SoftmaxPopulation(PolynomialFeatures(1, low=[-1.0] * 4, high=[1.0] * 4), A)
    end = torch.rand(T, generator=g) < 0.1
    is_init = torch.cat([torch.ones(1, dtype=torch.bool), end[:-1]])
    td = TensorDict({
        "observation": obs[:-1], "action": torch.randint(A, (T,), generator=g), "is_init": is_init,
        "behaviour_prob": torch.full((T,), 1.0 / A),
        "next": {"observation": obs[1:], "reward": torch.rand(T, 1, generator=g), "cost": torch.rand(T, 1, generator=g),
                 "terminated": end[:, None], "truncated": torch.zeros(T, 1, dtype=torch.bool), "done": end[:, None]},
    }, batch_size=[T])
    return td, pop, feats


def describe(ev: LSTDQEvaluator) -> str:
    """Which of the evaluator's exact forms a call takes (they differ in cost, not in result)."""
    d = ev.phi.shape[1]
    solve = (f"state-level (Woodbury) {ev.live_next.numel()} x {ev.live_next.numel()} LU per policy" if ev.woodbury
             else f"{d} x {d} LU per policy, cross term {ev.cross_form}")
    if ev.pair_form:
        boot = "per (taken pair, next state)"
    else:
        boot = ("per trajectory" if ev.by_trajectory else "per merged row") + (
            ", -phi^T w and w_last parts from [B, A, F, F] moments" if ev.boot_moments is not None else "")
    return f"{solve}; bootstrap {boot}"


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policies", type=int, default=64, help="N (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per setting (default: %(default)s)")
    p.add_argument("--settings", nargs="+", default=["tabular", "continuous"], choices=("tabular", "continuous"))
    p.add_argument("--profile", action="store_true",
                   help="also print the top operators (self CPU time, 1 thread) of one batched and one one-policy call")
    args = p.parse_args(argv)
    default_threads = torch.get_num_threads()
    print(f"LSTDQEvaluator, N = {args.policies}: one batched call vs a loop of one-policy calls; threads 1 and "
          f"default {default_threads}; medians of {args.repeats} alternated calls (A B A B)")
    for kind in args.settings:
        T = 50_000 if kind == "tabular" else 20_000
        td, pop, feats = synthetic(kind, T)
        ev = LSTDQEvaluator(td, pop, feats, gamma=0.95)
        theta = torch.randn(args.policies, pop.param_dim, generator=torch.Generator().manual_seed(1))
        print(f"  {kind:10s} solve: {describe(ev)}")
        batched = lambda: ev(theta)  # noqa: E731
        loop = lambda: [ev(theta[n:n + 1]) for n in range(args.policies)]  # noqa: E731
        for threads in (1, default_threads):
            torch.set_num_threads(threads)
            batched(), loop()  # warm-up
            times = {"batched": [], "loop": []}
            for _ in range(args.repeats):
                times["batched"].append(timed(batched))
                times["loop"].append(timed(loop))
            b, lp = statistics.median(times["batched"]), statistics.median(times["loop"])
            print(f"  {kind:10s} T = {T}, rows after merging {ev.phi.shape[0]}, d = {ev.phi.shape[1]}, "
                  f"{threads} thread(s): batched {b * 1e3:8.1f} ms, loop {lp * 1e3:8.1f} ms, ratio {lp / b:5.1f}x")
        if args.profile:
            torch.set_num_threads(1)
            for label, fn in (("batched", batched), ("one policy", lambda: ev(theta[:1]))):
                fn()
                with torch.profiler.profile() as prof:
                    fn()
                print(f"  {kind} {label} call, 1 thread, top operators by self CPU time:")
                print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=8))
        torch.set_num_threads(default_threads)


if __name__ == "__main__":
    main()
