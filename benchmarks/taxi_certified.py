"""run_offline_cce on gymnasium's Taxi-v4 with a cost transform, judged by exact evaluation of gymnasium's own table.

    python -m benchmarks.taxi_certified --seeds 0 1 2 3 4 --alpha 3 --holdout-bound doubly_robust
    python -m benchmarks.taxi_certified --seeds 0 1 2 3 4 --alpha 3 --holdout-bound auto

(``python -m`` from the repository root, so the checkout's ``safe_cce`` is the one imported.)

A problem this project did not write, as a TorchRL user runs it: ``GymEnv("Taxi-v4",
categorical_action_encoding=True)`` (500 states, 6 actions), ``InitTracker`` and a cost 1 on
entering the middle row's three centre cells (a torchrl ``UnaryTransform``), gamma 0.95; a
``Collector`` drives the behaviour, a softmax with logit 3 on the action of the Lagrangian policy at
lambda = 2 (0.8 on it; exact V -10.27, G 2.479); :func:`~safe_cce.pipelines.run_offline_cce` with
LSTDQ over one-hot features searches the softmax family from it and checks the search's policy,
its interpolations and the behaviour on the held-out half (``--holdout-bound``: ``auto`` gives the
tabular certificate for state indices; ``doubly_robust`` the doubly robust check, its control
variate fitted on the search part; ``guarded`` that check and the importance-weighted guard). The truth: gymnasium's ``env.unwrapped.P`` as a CMDP, the
returned policy's table evaluated exactly, and the LP optimum at alpha. Per seed one line: what
was returned and claimed, exact V and G, the certificate's bounds and whether they hold; then the
mean and worst over the seeds. ``--cache DIR`` keeps each seed's collected data.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import torch
from torchrl.collectors import Collector
from torchrl.envs import Compose, GymEnv, InitTracker, TransformedEnv, UnaryTransform

from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.cmdp.model import CMDPModel
from safe_cce.cmdp.solvers import solve_cmdp_lp, value_iteration
from safe_cce.cmdp.toy_text import toy_text_model
from safe_cce.modules import OneHotFeatures, SoftmaxPopulation
from safe_cce.pipelines import OfflineCCEConfig, run_offline_cce
from safe_cce.utils.registry import HOLDOUT_BOUNDS

GAMMA, STATES, ACTIONS = 0.95, 500, 6


def in_zone(obs: torch.Tensor) -> torch.Tensor:
    """Whether Taxi's state index puts the taxi in row 2, columns 1-3 (state = ((row 5 + col) 5 + passenger) 4 + dest)."""
    row, col = obs // 100, (obs // 20) % 5
    return (row == 2) & (col >= 1) & (col <= 3)


def taxi_model() -> CMDPModel:
    """gymnasium's own Taxi-v4 table as a CMDP: terminal steps lead to an absorbing state 500 worth 0."""
    env = gym.make("Taxi-v4").unwrapped
    return toy_text_model(env.P, lambda s: float(in_zone(torch.tensor(s))), torch.as_tensor(env.initial_state_distrib),
                          GAMMA)


def make_env() -> TransformedEnv:
    cost = UnaryTransform(in_keys=["observation"], out_keys=["cost"], fn=lambda o: in_zone(o).float().unsqueeze(-1))
    return TransformedEnv(GymEnv("Taxi-v4", categorical_action_encoding=True), Compose(InitTracker(), cost))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--frames", type=int, default=100_000, help="behaviour transitions per seed (default: %(default)s)")
    p.add_argument("--alpha", type=float, default=3.0, help="the threshold on G (default: %(default)s)")
    p.add_argument("--holdout-bound", default="doubly_robust", choices=HOLDOUT_BOUNDS,
                   help="how a held-out candidate is bounded (OfflineCCEConfig.holdout_bound; default: %(default)s)")
    p.add_argument("--iterations", type=int, default=10, help="CE iterations (default: %(default)s)")
    p.add_argument("--samples", type=int, default=64, help="policies per CE iteration (default: %(default)s)")
    p.add_argument("--cache", type=Path, default=None, help="folder to keep each seed's collected data in")
    args = p.parse_args(argv)
    model = taxi_model()
    lp = solve_cmdp_lp(model, torch.tensor([args.alpha], dtype=torch.float64))
    pop = SoftmaxPopulation(OneHotFeatures(STATES), ACTIONS)
    best = value_iteration(model, model.reward - 2.0 * model.cost[..., 0]).policy[:STATES].argmax(-1)
    theta_b = torch.zeros(ACTIONS, STATES)
    theta_b[best, torch.arange(STATES)] = 3.0
    theta_b = theta_b.reshape(-1)

    def table(theta):  # the absorbing state's row is never used
        probs = pop.probs_table(theta[None], STATES)[0].double()
        return torch.nn.functional.pad(probs, (0, 0, 0, 1), value=1.0 / ACTIONS)

    behaviour = evaluate_policy(model, table(theta_b))
    print(f"Taxi-v4, gamma {GAMMA}, alpha {args.alpha}, {args.frames} transitions, holdout_bound "
          f"{args.holdout_bound}; behaviour exact V {float(behaviour['value']):.3f}, G "
          f"{float(behaviour['constraint'][0]):.3f}; LP optimum V {float(lp.value):.3f}")
    rows = []
    for seed in args.seeds:
        env = make_env()
        env.set_seed(seed)
        torch.manual_seed(seed)  # the actor samples from torch's global generator
        path = None if args.cache is None else args.cache / f"taxi-{args.frames}-seed{seed}.pt"
        t0 = time.perf_counter()
        if path is not None and path.is_file():
            data = torch.load(path, weights_only=False)
        else:
            collector = Collector(env, pop.actor(theta_b), frames_per_batch=args.frames, total_frames=args.frames)
            data = next(iter(collector))
            collector.shutdown()
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                torch.save(data, path)
        config = OfflineCCEConfig(iterations=args.iterations, samples=args.samples, seed=seed,
                                  holdout_bound=args.holdout_bound)
        with tempfile.TemporaryDirectory() as out:
            res = run_offline_cce(make_env(), data, pop, OneHotFeatures(STATES), Path(out) / "run", config=config,
                                  gamma=GAMMA, thresholds=[args.alpha], theta0=theta_b, fallback=theta_b,
                                  progress=False)
        exact = evaluate_policy(model, table(res["theta"]))
        v, g = float(exact["value"]), float(exact["constraint"][0])
        cert = res["certificate"]
        holds = g <= cert["constraint_bound"][0] + 1e-9 and v >= cert["value_bound"] - 1e-9
        rows.append({"V": v, "G": g, "certified": res["certified"], "false": res["certified"] and g > args.alpha})
        print(f"  seed {seed}: returned {res['returned']:>9s}, exact V {v:8.3f} G {g:6.3f}; bounds V >= "
              f"{cert['value_bound']:8.3f}, G <= {cert['constraint_bound'][0]:6.3f} ({'hold' if holds else 'MISS'}); "
              f"{time.perf_counter() - t0:.0f} s; {res['claim']}")
        for c in cert["candidates"]:
            guard = ("" if "guard_constraint_bound" not in c else
                     f"; the guard's G bound {c['guard_constraint_bound'][0]:6.3f}")
            print(f"      {c['label']:>18s}: held-out V {c['value_estimate']:8.3f} (bound {c['value_bound']:8.3f}), G "
                  f"{c['constraint_estimate'][0]:6.3f} (bound {c['constraint_bound'][0]:6.3f}){guard}; "
                  f"{'certified' if c['certified'] else 'not certified'}")
    values = [r["V"] for r in rows]
    print(f"  mean V {statistics.mean(values):.3f}, worst {min(values):.3f}; certified "
          f"{sum(r['certified'] for r in rows)}/{len(rows)}; false claims {sum(r['false'] for r in rows)}")


if __name__ == "__main__":
    main()
