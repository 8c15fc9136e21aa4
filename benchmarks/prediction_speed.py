"""Speed of the batched off-policy evaluators against a naive numpy ETD (a measurement, not a test).

    python -m benchmarks.prediction_speed [--policies 64] [--steps 20000] [--threads 1 0] [--rounds 3]

Workload: ``--steps`` transitions of the 450-state chain walk under the uniform policy, tabular
(one-hot) value and policy features, ``--policies`` random softmax target policies. In each
round, for each thread setting in turn (A B A B ..., so that both see the same machine load),
it times:

* ``numpy``: the paper's ETD recursion in numpy, one policy at a time
  (``benchmarks/numpy_etd.py``), on ``--reference-policies`` of the policies, scaled to N;
* for each evaluator (incremental ETD, closed-form ETD, incremental PTD, closed-form PTD):
  one batched evaluator call over all N policies (importance ratios included), the kernel
  alone on the same ratios, and the evaluator called once per policy (on ``--loop-policies``
  of them, scaled to N);
* ``solve``: the batched closed-form solve of the N emphatic LSTD systems.

It prints a table of medians over the rounds and one JSON line: wall seconds, policy-transitions
per second, the speed-up over numpy and the batched-over-loop speed-up, per thread setting
(0 = torch's default), and the ratio of each timing to the 1-thread one.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

import safe_cce_envs as envs
try:
    from benchmarks.numpy_etd import numpy_etd
except ImportError:  # run as a script: benchmarks/ itself is on sys.path
    from numpy_etd import numpy_etd
from safe_cce.data.dataset import UniformBehaviour, collect
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction import emphatic_statistics, solve_statistics
from safe_cce.prediction.evaluators import METHODS, OffPolicyEvaluator
from safe_cce.utils.threads import DEFAULT_THREADS, check_threads, limited_threads


def _threads(value: str) -> int:
    try:
        return check_threads(value)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _seconds(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def _setup(args):
    env = envs.make("chain_walk", batch_size=[1], horizon=args.steps)
    dataset = collect(env, UniformBehaviour(env.num_actions), args.steps, seed=args.seed)
    S = env.num_states
    pop = SoftmaxPopulation(OneHotFeatures(S), env.num_actions)
    feats = OneHotFeatures(S)
    initial = env.model.initial.double() @ feats.features(torch.arange(S)).double()
    theta = 0.5 * torch.randn(args.policies, pop.param_dim, generator=torch.Generator().manual_seed(args.seed))
    evs = {m: OffPolicyEvaluator(dataset, pop, feats, gamma=env.gamma, initial_features=initial, method=m)
           for m in args.methods}
    return evs, theta


def _round(evs: dict, theta: torch.Tensor, args) -> dict:
    """One timing of every kernel at the current thread count: ``{name: seconds}``."""
    N = theta.shape[0]
    ev = next(iter(evs.values()))
    eta = ev.importance_ratios(theta)
    phi, nphi, sig, st = (x.numpy() for x in (ev.phi, ev.next_phi, ev.signals, ev.starts))
    eta_np = eta.numpy()
    k = min(args.reference_policies, N)
    ref = {}
    out = {"numpy": _seconds(lambda: ref.update(
        w=[numpy_etd(phi, nphi, sig, eta_np[i], ev.gamma, lam=ev.lam, step_size=ev.step_size, starts=st)
           for i in range(k)])) * N / k}
    for method, e in evs.items():
        out[f"{method}/batched"] = _seconds(lambda: e(theta))
        out[f"{method}/kernel"] = _seconds(lambda: e.solve_weights(eta))
        kl = min(args.loop_policies, N)
        out[f"{method}/loop"] = _seconds(lambda: [e(theta[i:i + 1]) for i in range(kl)]) * N / kl
    A, c = emphatic_statistics(ev.phi, ev.next_phi, ev.signals, eta, ev.gamma, lam=ev.lam, starts=ev.starts)
    out["solve"] = _seconds(lambda: solve_statistics(A, c))
    if "etd" in evs:  # the reference computes the same numbers as the batched kernel
        w = evs["etd"].solve_weights(eta[:k]).numpy()
        out["numpy_max_rel_diff"] = float(np.abs(np.stack(ref["w"]) - w).max() / np.abs(w).max())
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policies", type=int, default=64, help="population size N (default: %(default)s)")
    p.add_argument("--steps", type=int, default=20_000, help="transitions T (default: %(default)s)")
    p.add_argument("--loop-policies", type=int, default=8,
                   help="policies timed one by one; the loop time is scaled to N (default: %(default)s)")
    p.add_argument("--reference-policies", type=int, default=4,
                   help="policies the numpy reference runs; its time is scaled to N (default: %(default)s)")
    p.add_argument("--threads", nargs="+", default=[DEFAULT_THREADS, 0], type=_threads,
                   help="thread settings, alternated in each round; 0 = torch's default (default: %(default)s)")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds; medians are reported (default: %(default)s)")
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--seed", type=int, default=0, help="seed of the data and the policies (default: %(default)s)")
    args = p.parse_args(argv)
    settings = list(dict.fromkeys(args.threads))

    evs, theta = _setup(args)
    N, T = theta.shape[0], args.steps
    runs = {n: [] for n in settings}
    threads_used = {}
    for _ in range(args.rounds):
        for n in settings:
            with limited_threads(n) as used:
                threads_used[n] = used
                runs[n].append(_round(evs, theta, args))
    result = {"policies": N, "transitions": T, "features": int(evs[args.methods[0]].phi.shape[1]),
              "rounds": args.rounds, "settings": {}}
    for n in settings:
        med = {key: statistics.median(r[key] for r in runs[n]) for key in runs[n][0] if key != "numpy_max_rel_diff"}
        ref = med["numpy"]
        s = {"threads": threads_used[n], "median_seconds": {k: round(v, 4) for k, v in med.items()},
             "numpy_policy_transitions_per_second": round(N * T / ref)}
        if "numpy_max_rel_diff" in runs[n][0]:
            s["numpy_vs_etd_max_rel_diff"] = max(r["numpy_max_rel_diff"] for r in runs[n])
        for method in args.methods:
            b, kern, loop = (med[f"{method}/{x}"] for x in ("batched", "kernel", "loop"))
            s[method] = {
                "policy_transitions_per_second": round(N * T / b),
                "speedup_over_numpy": round(ref / b, 1),
                "kernel_speedup_over_numpy": round(ref / kern, 1),
                "batched_over_loop": round(loop / b, 1),
            }
        result["settings"][str(n)] = s
    base = result["settings"].get("1")
    if base is not None:
        for key, s in result["settings"].items():
            s["seconds_over_1_thread"] = {
                k: round(v / base["median_seconds"][k], 2) for k, v in s["median_seconds"].items()
                if base["median_seconds"][k] > 0}
    _print_table(result, args.methods)
    print(json.dumps(result))
    return result


def _print_table(result: dict, methods) -> None:
    for key, s in result["settings"].items():
        label = f"threads={key} ({s['threads']} in use)"
        print(f"{label}: numpy reference {s['numpy_policy_transitions_per_second']:.3g} policy-transitions/s "
              f"({s['median_seconds']['numpy']:.2f} s)")
        for m in methods:
            r, sec = s[m], s["median_seconds"]
            print(f"  {m:9s} batched {sec[m + '/batched']:8.4f} s  {r['policy_transitions_per_second']:10.3g}/s  "
                  f"x{r['speedup_over_numpy']:6.1f} numpy (kernel x{r['kernel_speedup_over_numpy']:6.1f})  "
                  f"loop {sec[m + '/loop']:8.3f} s  batched/loop x{r['batched_over_loop']:5.1f}")
        print(f"  solve     {s['median_seconds']['solve']:.4f} s;  numpy vs batched ETD max rel. diff "
              f"{s.get('numpy_vs_etd_max_rel_diff', float('nan')):.1e}")


if __name__ == "__main__":
    main()
