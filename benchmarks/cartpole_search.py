"""run_offline_cce on the README's CartPole block with 20,000 transitions: which search evaluator, judged by Monte Carlo.

    python -m benchmarks.cartpole_search --seeds 0 1 2 3 4                       # "auto" against "lstdq"
    python -m benchmarks.cartpole_search --seeds 0 --evaluators auto lstdq-dr etd-lstd

(``python -m`` from the repository root, so the checkout's ``safe_cce`` is the one imported.)

The README's problem as a user writes it: gymnasium's CartPole-v1 through ``GymEnv``, a cost 1 on
every step that ends with ``|x| > 0.1`` (a ``UnaryTransform``), gamma 0.95, alpha 2.5, the linear
softmax behaviour of the README collected by a ``Collector``, RBF 3^4 value features over the box,
``run_offline_cce`` with neither ``theta0`` nor ``fallback`` (the behaviour is solved for from the
recorded probabilities) and 12 CE iterations of 48. For each seed and evaluator (run in turn) one
line: what came back and what was claimed, and the Monte Carlo V and G (300 episodes, a gymnasium
vector env) of the returned policy, the behaviour and the search's own policy; then the mean and
worst returned V and the count of false claims (certified, but the Monte Carlo G more than two
standard errors above alpha).
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

import gymnasium as gym
import torch
from torchrl.collectors import Collector
from torchrl.envs import Compose, GymEnv, GymWrapper, InitTracker, TransformedEnv, UnaryTransform

from safe_cce.modules import PolynomialFeatures, RadialBasisFeatures, SoftmaxPopulation
from safe_cce.pipelines import OfflineCCEConfig, episode_returns, run_offline_cce
from safe_cce.pipelines.offline_cce import OFFLINE_EVALUATORS
from safe_cce.utils.threads import limited_threads

BOX = torch.tensor([2.4, 3.0, 0.21, 3.0])
BEHAVIOUR = torch.tensor([0.0, 0.0, 0.0, -0.5, -0.25, 0.0, 0.0, 0.0, 0.5, 0.25])  # the README's weak balancer
GAMMA, ALPHA = 0.95, 2.5


def cost():
    return UnaryTransform(in_keys=["observation"], out_keys=["cost"], fn=lambda o: (o[..., :1].abs() > 0.1).float())


def collect(policy: SoftmaxPopulation, seed: int, frames: int):
    env = TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True), Compose(InitTracker(), cost()))
    env.set_seed(seed)
    torch.manual_seed(seed)  # the behaviour actor samples from torch's global generator
    collector = Collector(env, policy.actor(BEHAVIOUR), frames_per_batch=frames, total_frames=frames)
    data = next(iter(collector))
    collector.shutdown()
    return env, data


def monte_carlo(policy: SoftmaxPopulation, theta: torch.Tensor, episodes: int, seed: int) -> dict:
    venv = TransformedEnv(GymWrapper(gym.make_vec("CartPole-v1", num_envs=episodes, vectorization_mode="sync",
                                                  vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}),
                                     categorical_action_encoding=True), cost())
    return episode_returns(venv, policy.actor(theta), gamma=GAMMA, steps=150, seed=seed)


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="seeds (default: %(default)s)")
    p.add_argument("--evaluators", nargs="+", default=["auto", "lstdq"], choices=["auto", *OFFLINE_EVALUATORS],
                   help="search evaluators, run in turn per seed (default: %(default)s)")
    p.add_argument("--frames", type=int, default=20_000, help="behaviour transitions (default: %(default)s)")
    p.add_argument("--episodes", type=int, default=300, help="Monte Carlo episodes (default: %(default)s)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default: %(default)s)")
    args = p.parse_args(argv)
    policy = SoftmaxPopulation(PolynomialFeatures(1, low=-BOX, high=BOX), num_actions=2)
    rows = []
    with limited_threads(args.threads):
        for seed in args.seeds:
            env, data = collect(policy, seed, args.frames)
            behaviour = monte_carlo(policy, BEHAVIOUR, args.episodes, 1000 + seed)
            for name in args.evaluators:
                with tempfile.TemporaryDirectory() as out:
                    s = run_offline_cce(env, data, policy, RadialBasisFeatures(3, low=-BOX, high=BOX), Path(out) / "run",
                                        config=OfflineCCEConfig(iterations=12, samples=48, seed=seed, evaluator=name),
                                        gamma=GAMMA, thresholds=[ALPHA], progress=False)
                got = monte_carlo(policy, s["theta"], args.episodes, 1000 + seed)
                search = monte_carlo(policy, s["search_theta"], args.episodes, 1000 + seed)
                false = s["certified"] and got["constraint_mean"][0] > ALPHA + 2 * got["constraint_se"][0]
                rows.append({"seed": seed, "asked": name, "evaluator": s["evaluator"], "returned": s["returned"],
                             "certified": s["certified"], "false": false, "V": got["value_mean"],
                             "G": got["constraint_mean"][0]})
                print(f"seed {seed} {name} ({s['evaluator']}): returned {s['returned']}, "
                      f"{'certified' if s['certified'] else 'NOT certified'}{' FALSE' if false else ''}; Monte Carlo "
                      f"V / G: returned {got['value_mean']:.3f} +- {got['value_se']:.3f} / {got['constraint_mean'][0]:.3f}"
                      f" +- {got['constraint_se'][0]:.3f}, behaviour {behaviour['value_mean']:.3f} / "
                      f"{behaviour['constraint_mean'][0]:.3f}, search {search['value_mean']:.3f} / "
                      f"{search['constraint_mean'][0]:.3f}", flush=True)
    for name in args.evaluators:
        mine = [r for r in rows if r["asked"] == name]
        values = [r["V"] for r in mine]
        print(f"{name}: returned V mean {statistics.mean(values):.3f}, worst {min(values):.3f}; certified "
              f"{sum(r['certified'] for r in mine)}/{len(mine)}; false claims {sum(r['false'] for r in mine)}")
    return rows


if __name__ == "__main__":
    main()
