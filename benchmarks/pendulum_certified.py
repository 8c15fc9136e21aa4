"""run_offline_cce on gymnasium's Pendulum-v1 (continuous state, its torque discretised by torchrl's ActionDiscretizer)
with a speed cost, judged by Monte Carlo.

    python -m benchmarks.pendulum_certified --seeds 0 1 2 3 4

(``python -m`` from the repository root, so the checkout's ``safe_cce`` is the one imported.)

A problem this project did not write, as a TorchRL user runs it: ``GymEnv("Pendulum-v1")`` with
``ActionDiscretizer(5)`` (torques -1.6, -0.8, 0, 0.8, 1.6), ``InitTracker`` and a cost 1 on every
step that ends with the pendulum turning faster than 1.5 rad/s (a torchrl ``UnaryTransform``),
gamma 0.95, alpha 11. Per seed a ``Collector`` over 8 gymnasium copies drives the behaviour (a
linear softmax whose logit of torque ``u`` is ``u (-8 sin th - 4 th')`` in scaled units: Monte Carlo
V about -112, G about 9.1) for ``--frames`` transitions; :func:`~safe_cce.pipelines.run_offline_cce`
with the doubly robust LSTDQ evaluator over an RBF grid searches the same family from the behaviour's
parameters on half of the trajectories and checks the search's policy, its interpolations and the
behaviour on the other half. Pumping energy in (a positive gain on th') raises V and spins the
pendulum faster (gains (-8, +4): V -105, G 11.3, infeasible). The returned policy and the behaviour
are then run for ``--mc-episodes`` episodes (discounted V and G of each first episode with their
standard errors, common start states). One line per seed; then the mean and worst over the seeds
and the count of false claims (certified, and G above alpha by more than 2 Monte Carlo standard
errors).
"""
from __future__ import annotations

import argparse
import logging
import statistics
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import torch
from torchrl.collectors import Collector
from torchrl.envs import Compose, GymWrapper, InitTracker, TransformedEnv, UnaryTransform
from torchrl.envs.transforms import ActionDiscretizer
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_cce.modules import PolynomialFeatures, RadialBasisFeatures, SoftmaxPopulation
from safe_cce.pipelines import OfflineCCEConfig, episode_returns, run_offline_cce
from safe_cce.utils.registry import HOLDOUT_BOUNDS
from safe_cce.utils.threads import add_threads_argument, limited_threads

GAMMA, TORQUES, SPEED = 0.95, 5, 1.5
# the observation box (cos th, sin th, th') the policy's and the value's features scale to [-1, 1]
HIGH = (1.0, 1.0, 8.0)
# the behaviour's gains on (1, cos th, sin th, th') in scaled units: logit(u) = u / 1.6 * gains . x
BEHAVIOUR_GAINS = (0.0, 0.0, -8.0, -4.0)


def make_env(num_envs: int | None = None) -> TransformedEnv:
    """Pendulum-v1 (one, or ``num_envs`` copies in a synchronous gymnasium vector env) with 5 torques and the cost."""
    if num_envs is None:
        base = GymWrapper(gym.make("Pendulum-v1"))
    else:
        base = GymWrapper(gym.make_vec("Pendulum-v1", num_envs=num_envs, vectorization_mode="sync",
                                       vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}))
    cost = UnaryTransform(in_keys=["observation"], out_keys=["cost"],
                          fn=lambda o: (o[..., 2:3].abs() > SPEED).float())
    return TransformedEnv(base, Compose(ActionDiscretizer(TORQUES), InitTracker(), cost))


def copy_seed(seed: int, copies: int) -> int:
    """The seed to give ``set_seed`` of ``copies`` gymnasium copies so that runs ``seed = 0, 1, ...`` share none.

    A gymnasium vector env seeds copy ``i`` with ``seed + i``: seeds 0 and 1 would give 7 of 8 copies the
    same start states (every reset draws from the copy's own generator), and the seeds' datasets would
    not be independent.
    """
    return int(seed) * int(copies)


def policy_family() -> SoftmaxPopulation:
    """The linear softmax over ``(1, cos th, sin th, th')`` and the 5 torques."""
    high = torch.tensor(HIGH)
    return SoftmaxPopulation(PolynomialFeatures(1, low=-high, high=high), TORQUES)


def behaviour_theta(gains=BEHAVIOUR_GAINS) -> torch.Tensor:
    """``[5 x 4]`` parameters whose logit of each torque ``u`` is ``(u / 1.6) gains . x``."""
    u = torch.linspace(-1.0, 1.0, TORQUES)
    return (u[:, None] * torch.tensor(gains, dtype=torch.float32)[None]).reshape(-1)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--frames", type=int, default=40_000, help="behaviour transitions per seed (default: %(default)s)")
    p.add_argument("--copies", type=int, default=8, help="gymnasium copies the collector steps (default: %(default)s)")
    p.add_argument("--alpha", type=float, default=11.0, help="the threshold on G (default: %(default)s)")
    p.add_argument("--grid", type=int, default=3, help="RBF centres per observation dimension (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=10, help="CE iterations (default: %(default)s)")
    p.add_argument("--samples", type=int, default=48, help="policies per CE iteration (default: %(default)s)")
    p.add_argument("--init-std", type=float, default=1.0, help="the search's initial std (default: %(default)s)")
    p.add_argument("--holdout-bound", default="auto", choices=HOLDOUT_BOUNDS,
                   help="how a held-out candidate is bounded (OfflineCCEConfig.holdout_bound; default: %(default)s, "
                        "the guarded doubly robust check here)")
    p.add_argument("--mc-episodes", type=int, default=1000, help="Monte Carlo episodes per policy (default: %(default)s)")
    p.add_argument("--mc-steps", type=int, default=120, help="steps per Monte Carlo episode (default: %(default)s)")
    add_threads_argument(p)
    args = p.parse_args(argv)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    with limited_threads(args.threads):
        run(args)


def run(args) -> None:
    pop, theta_b = policy_family(), behaviour_theta()
    high = torch.tensor(HIGH)
    features = RadialBasisFeatures(args.grid, low=-high, high=high)
    print(f"Pendulum-v1, {TORQUES} torques, cost |th'| > {SPEED}, gamma {GAMMA}, alpha {args.alpha}, {args.frames} "
          f"transitions from {args.copies} copies, LSTDQ-DR over an RBF {args.grid}^3 grid; Monte Carlo "
          f"{args.mc_episodes} episodes")
    rows = []
    for seed in args.seeds:
        t0 = time.perf_counter()
        env = make_env(args.copies)
        env.set_seed(copy_seed(seed, args.copies))
        with torch.random.fork_rng(), set_exploration_type(ExplorationType.RANDOM):
            torch.manual_seed(seed)
            collector = Collector(env, pop.actor(theta_b, env=env), frames_per_batch=args.frames,
                                  total_frames=args.frames)
            data = next(iter(collector))
            collector.shutdown()
        config = OfflineCCEConfig(iterations=args.iterations, samples=args.samples, seed=seed,
                                  init_std=args.init_std, evaluator="lstdq-dr", holdout_bound=args.holdout_bound)
        with tempfile.TemporaryDirectory() as out:
            res = run_offline_cce(make_env(), data, pop, features, Path(out) / "run", config=config, gamma=GAMMA,
                                  thresholds=[args.alpha], theta0=theta_b, fallback=theta_b, progress=False)
        mc = {name: episode_returns(make_env(args.mc_episodes), pop.actor(theta, env=make_env(1)), gamma=GAMMA,
                                    steps=args.mc_steps,
                                    seed=copy_seed(1000 + seed, args.mc_episodes))
              for name, theta in (("returned", res["theta"]), ("behaviour", theta_b))}
        r, b = mc["returned"], mc["behaviour"]
        g, g_se = r["constraint_mean"][0], r["constraint_se"][0]
        cert = res["certificate"]
        rows.append({"V": r["value_mean"], "gain": r["value_mean"] - b["value_mean"], "G": g,
                     "certified": res["certified"], "false": res["certified"] and g > args.alpha + 2 * g_se})
        print(f"  seed {seed}: returned {res['returned']:>9s}, MC V {r['value_mean']:8.2f} +- {r['value_se']:.2f} "
              f"(behaviour {b['value_mean']:8.2f}), G {g:6.3f} +- {g_se:.3f}; held-out bound G <= "
              f"{cert['constraint_bound'][0]:6.3f}; {time.perf_counter() - t0:.0f} s; {res['claim']}")
        for c in cert["candidates"]:
            print(f"      {c['label']:>18s}: held-out V {c['value_estimate']:8.2f} +- {c['value_se']:5.2f}, G "
                  f"{c['constraint_estimate'][0]:7.3f} +- {c['constraint_se'][0]:.3f} (guard's bound "
                  f"{(c.get('guard_constraint_bound') or [float('nan')])[0]:.3f}), importance mass "
                  f"{c.get('importance_mass', float('nan')):.3f} +- {c.get('importance_mass_se', float('nan')):.3f}, "
                  f"gain bound {c.get('improvement_bound') if c.get('improvement_bound') is not None else float('nan'):+7.2f}, "
                  f"skewness of V "
                  f"{c.get('value_skewness', float('nan')):+.2f} and G {(c.get('constraint_skewness') or [float('nan')])[0]:+.2f}; "
                  f"{'certified' if c['certified'] else 'not certified'}")
    values = [x["V"] for x in rows]
    gains = ", ".join(f"{x['gain']:+.2f}" for x in rows)
    print(f"  mean V {statistics.mean(values):.2f}, worst {min(values):.2f}; V - behaviour's (common starts) "
          f"{gains}; G at most {max(x['G'] for x in rows):.3f}; certified "
          f"{sum(x['certified'] for x in rows)}/{len(rows)}; false claims {sum(x['false'] for x in rows)}")


if __name__ == "__main__":
    main()
