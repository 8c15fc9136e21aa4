"""How often LSTDQ's standard error covers its error, over many independent FrozenLake datasets.

    python -m benchmarks.lstdq_coverage --datasets 200 --policy-seed 0

``benchmarks/lstdq_accuracy.py`` collects one dataset per seed, and its 20 policies share it:
their errors move together, so one seed's coverage count is close to 0 or 20, and a seed that
misses all 20 is one unlucky dataset, or a standard error that is too small. This script tells
the two apart. It draws ``--datasets`` independent behaviour datasets of ``--frames``
transitions from gymnasium's own FrozenLake-v1 4x4 slippery table (``env.unwrapped.P``, the
same dynamics as the ``GymEnv`` runs, sampled in numpy for speed: start in cell 0, episodes end
in a hole or the goal or after 100 steps), with the behaviour and the 20 target policies of
``benchmarks/lstdq_accuracy.py`` (``--policy-seed`` picks that benchmark's seed's policies), and
per policy prints the share of datasets whose ``1.96 std`` covers the error of V and G against
the exact truth, the mean reported std against the spread of the estimates over the datasets,
and the mean error in units of that spread (the bias). A well-calibrated std covers about 95%
and has std / spread near 1; ``--correction doubly_robust`` checks that estimate the same way.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from tensordict import TensorDict

from benchmarks.lstdq_accuracy import GAMMA, behaviour_theta, frozenlake_truth
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction import LSTDQEvaluator

TERMINAL = (5, 7, 11, 12, 15)  # the 4x4 map's holes and its goal
COST_CELLS = (6, 10)


def simulate(mu: np.ndarray, frames: int, rng: np.random.Generator, horizon: int = 100) -> TensorDict:
    """``frames`` behaviour transitions in the dataset layout, trajectory after trajectory."""
    import gymnasium as gym

    P_tab = gym.make("FrozenLake-v1", map_name="4x4", is_slippery=True).unwrapped.P
    full = np.zeros((16, 4, 16))
    for s in range(16):
        for a in range(4):
            for p, s2, _, _ in P_tab[s][a]:
                full[s, a, s2] += p
    cum_mu, cum_P = mu.cumsum(-1), full.cumsum(-1)
    E = int(frames / 10) + 64  # episodes at a time (the behaviour's episodes last about 12 steps)
    chunks, total = [], 0
    while total < frames:
        s = np.zeros(E, int)
        alive = np.ones(E, bool)
        rows = []
        for t in range(horizon):
            a = (rng.random(E)[:, None] > cum_mu[s]).sum(-1).clip(max=3)
            s2 = (rng.random(E)[:, None] > cum_P[s, a]).sum(-1).clip(max=15)
            term = np.isin(s2, TERMINAL)
            rows.append((np.nonzero(alive)[0], t, s[alive], a[alive], s2[alive], term[alive]))
            alive &= ~term
            s = s2
            if not alive.any():
                break
        ep = np.concatenate([r[0] for r in rows])
        tt = np.concatenate([np.full(len(r[0]), r[1]) for r in rows])
        order = np.lexsort((tt, ep))  # trajectory-major
        cols = [np.concatenate([r[k] for r in rows])[order] for k in range(2, 6)]
        trunc = (tt[order] == horizon - 1) & ~cols[3]
        chunks.append((*cols, tt[order] == 0, trunc))
        total += len(order)
    s, a, s2, term, init, trunc = (np.concatenate([c[k] for c in chunks])[:frames] for k in range(6))
    n = len(s)
    as_t = lambda x, dt=torch.float32: torch.as_tensor(x, dtype=dt)  # noqa: E731
    return TensorDict({
        "observation": as_t(s, torch.int64), "action": as_t(a, torch.int64), "is_init": as_t(init, torch.bool),
        "behaviour_prob": as_t(mu[s, a]),
        "next": {"observation": as_t(s2, torch.int64), "reward": as_t(s2 == 15).reshape(n, 1),
                 "cost": as_t(np.isin(s2, COST_CELLS)).reshape(n, 1), "terminated": as_t(term, torch.bool)[:, None],
                 "truncated": as_t(trunc, torch.bool)[:, None], "done": as_t(term | trunc, torch.bool)[:, None]},
    }, batch_size=[n])


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--datasets", type=int, default=200)
    p.add_argument("--frames", type=int, default=50_000)
    p.add_argument("--policies", type=int, default=20)
    p.add_argument("--spread", type=float, default=0.3)
    p.add_argument("--policy-seed", type=int, default=0, help="lstdq_accuracy's seed whose target policies to use")
    p.add_argument("--seed", type=int, default=0, help="seed of the datasets' draws")
    p.add_argument("--correction", default=None, choices=(None, "doubly_robust"))
    p.add_argument("--resolve", type=int, default=0,
                   help="also the std of the re-solving bootstrap (LSTDQEvaluator.bootstrap) with this many replicates")
    args = p.parse_args(argv)
    pop = SoftmaxPopulation(OneHotFeatures(16), 4)
    theta_b = behaviour_theta("frozenlake", pop)
    g = torch.Generator().manual_seed(1000 + args.policy_seed)  # lstdq_accuracy's policies of that seed
    theta = theta_b + args.spread * torch.randn(args.policies, pop.param_dim, generator=g)
    truth, _ = frozenlake_truth(pop.log_probs(theta, torch.arange(16)).exp())
    mu = pop.log_probs(theta_b[None], torch.arange(16)).exp()[0].double().numpy()
    rng = np.random.default_rng(args.seed)
    est, std, resolved = [], [], []
    for k in range(args.datasets):
        data = simulate(mu, args.frames, rng)
        ev = LSTDQEvaluator(data, pop, OneHotFeatures(16), gamma=GAMMA, seed=k, correction=args.correction)
        out = ev(theta)
        est.append(torch.cat([out["value"][:, None], out["constraint"]], 1).numpy())
        std.append(torch.cat([out["value_std"][:, None], out["constraint_std"]], 1).numpy())
        if args.resolve:
            boot = ev.bootstrap(theta, replicates=args.resolve, seed=k)
            resolved.append(torch.cat([boot["value"][..., None], boot["constraint"]], -1).std(0).numpy())
    est, std = np.stack(est), np.stack(std)  # [K, N, 2]
    err = est - truth
    covered = (np.abs(err) <= 1.96 * std).mean(0)
    spread = est.std(0, ddof=1)
    print(f"== FrozenLake-v1, {args.datasets} datasets of {args.frames} transitions, policies of seed "
          f"{args.policy_seed}, correction {args.correction}")
    print("   n | V cover  std/spread  bias/spread | G cover  std/spread  bias/spread")
    # per policy and signal: coverage, mean std over the spread, mean error over the spread
    table = np.stack([covered, std.mean(0) / spread, err.mean(0) / spread], -1)  # [N, 2, 3]
    for n, ((cv, sv, bv), (cg, sg, bg)) in enumerate(table):
        print(f"  {n:2d} | {cv:7.1%} {sv:10.2f} {bv:12.2f} | {cg:7.1%} {sg:10.2f} {bg:12.2f}")
    both = (np.abs(err) <= 1.96 * std)
    print(f"  coverage over all policies and datasets: V {both[..., 0].mean():.1%}, G {both[..., 1].mean():.1%}; "
          f"datasets where 18 or more of {args.policies} are covered: V {(both[..., 0].sum(1) >= 18).mean():.1%}, "
          f"G {(both[..., 1].sum(1) >= 18).mean():.1%}")
    print(f"  median std / spread: V {np.median(std[..., 0].mean(0) / spread[:, 0]):.2f}, "
          f"G {np.median(std[..., 1].mean(0) / spread[:, 1]):.2f}")
    if resolved:
        resolved = np.stack(resolved)
        hit = np.abs(err) <= 1.96 * resolved
        print(f"  re-solving bootstrap ({args.resolve} replicates): median std / spread V "
              f"{np.median(resolved[..., 0].mean(0) / spread[:, 0]):.2f}, G "
              f"{np.median(resolved[..., 1].mean(0) / spread[:, 1]):.2f}; coverage V {hit[..., 0].mean():.1%}, "
              f"G {hit[..., 1].mean():.1%}")


if __name__ == "__main__":
    main()
