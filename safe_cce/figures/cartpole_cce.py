"""Offline CCE on gymnasium's CartPole-v1 with a cost from a torchrl transform, checked by Monte Carlo.

    python -m recipes.cartpole_cce --out runs/cartpole --seeds 0 1 2 3 4

A problem this project did not write: CartPole-v1 through torchrl's ``GymEnv``, the cost 1 on
every step that ends with the cart more than 0.1 from the centre (``|x| > 0.1``, a torchrl
``UnaryTransform``), gamma 0.95 and alpha 2.5. Per seed, a torchrl ``Collector`` drives the
behaviour policy (a weak linear balancer, softmax over ``(1, x, x', th, th')``: Monte Carlo
V = 15.3, G = 2.26, feasible) for ``--frames`` transitions; :func:`~safe_cce.pipelines.offline_cce.run_offline_cce`
searches the same linear softmax family from the behaviour's parameters on half of the
trajectories, checks the search's policy, its interpolations toward the behaviour and the
behaviour on the other half, and returns the certified one with the best pessimistic value (or
the behaviour, said NOT certified). The constraint binds: stronger balancing raises V but, at
middle gains, moves the cart out (gains x1.5: V 16.7, G 2.76; x3: V 18.9, G 3.15). Both the
returned policy and the behaviour are then run for ``--mc-episodes`` episodes (discounted V and G
of each first episode, with standard errors). Writes into --out:

  results.csv        per seed and policy: Monte Carlo V, G and their SE, the offline estimate,
                     certified, the candidate returned
  summary.json       the settings, per seed the run's summary (claim, certificate) and the checks
  cartpole_cce.png   Monte Carlo V and G per seed, returned vs behaviour, alpha dashed
  seed_<k>/          each run's folder (metrics.csv, summary.json, final_policy.pt, checkpoint.pt)
"""
from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import torch

from safe_cce.modules.features import PolynomialFeatures, RadialBasisFeatures, StateFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.pipelines.offline_cce import OFFLINE_EVALUATORS, OfflineCCEConfig, episode_returns, run_offline_cce
from safe_cce.utils.registry import HOLDOUT_BOUNDS
from safe_cce.utils.threads import add_threads_argument, limited_threads

# the observation box the features scale to [-1, 1] (CartPole's velocities are unbounded; these cover
# where a balancing cart goes; the maps clamp outside)
OBS_HIGH = (2.4, 3.0, 0.21, 3.0)
# the behaviour: logit(right) - logit(left) = k . (1, x, x', th, th') in scaled units
BEHAVIOUR_GAINS = (0.0, 0.0, 0.0, 1.0, 0.5)
# the box of the value features' RBF grid: where the behaviour's data lie (the cost lives in x)
VALUE_HIGH = (0.6, 1.5, 0.21, 2.0)
DEFAULTS = {"gamma": 0.95, "alpha": 2.5, "cost_radius": 0.1, "frames": 20_000, "iterations": 12, "samples": 48,
            "init_std": 0.5, "mc_episodes": 300, "mc_steps": 150}


def default_evaluator() -> str:
    """The recipe's search evaluator: LSTDQ's doubly robust correction (``"lstdq-dr"``; the collector
    records the behaviour's probabilities). Unbiased whatever the value features, where LSTDQ alone
    put CartPole's G 131-143% high. At the defaults, seeds 0-4, the held-out check (guarded, the default)
    returns seed 2's search policy (Monte Carlo V 17.29 against the behaviour's 14.97) and the behaviour
    in the others (V 15.09 / 14.84 / 15.26 / 15.17), all feasible: the guard refuses the other search
    policies (README, the CartPole table); without it (``--holdout-bound doubly_robust``) seeds 0-3
    return search policies of V 16.82-18.07."""
    return "lstdq-dr"


def cost_transform(radius: float):
    """``cost [1]`` = 1 when the cart is more than ``radius`` from the centre (a torchrl transform)."""
    from torchrl.envs import UnaryTransform

    return UnaryTransform(in_keys=["observation"], out_keys=["cost"],
                          fn=lambda obs: (obs[..., :1].abs() > radius).float())


def make_env(radius: float, num_envs: int | None = None):
    """CartPole-v1 with the cost and InitTracker: one env (``GymEnv``), or ``num_envs`` copies in
    one synchronous gymnasium vector env (for the batched Monte Carlo check)."""
    from torchrl.envs import Compose, GymEnv, GymWrapper, InitTracker, TransformedEnv

    if num_envs is None:
        base = GymEnv("CartPole-v1", categorical_action_encoding=True)
    else:
        import gymnasium as gym

        vec = gym.make_vec("CartPole-v1", num_envs=num_envs, vectorization_mode="sync",
                           vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})
        base = GymWrapper(vec, categorical_action_encoding=True)
    return TransformedEnv(base, Compose(InitTracker(), cost_transform(radius)))


def policy_family() -> SoftmaxPopulation:
    """The linear softmax family over ``(1, x, x', th, th')`` scaled to the observation box."""
    high = torch.tensor(OBS_HIGH)
    return SoftmaxPopulation(PolynomialFeatures(1, low=-high, high=high), 2)


class CostAwareFeatures(StateFeatures):
    """f(s) = (a 3 x 3 x 3 x 3 RBF grid over :data:`VALUE_HIGH` with a constant, 1{|x| > radius}, min(|x|, 1)).

    The cost is a step in x that no smooth grid this coarse represents; giving the value its
    indicator (what the user who wrote the cost knows) brings LSTDQ's G of the behaviour from
    3.37 to 2.72 against a Monte Carlo 2.34 (seed 0, 10,000 transitions).
    """

    def __init__(self, radius: float) -> None:
        super().__init__()
        high = torch.tensor(VALUE_HIGH)
        self.grid, self.radius = RadialBasisFeatures(3, low=-high, high=high), float(radius)
        self.dim = self.grid.dim + 2

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs[..., :1].abs()
        return torch.cat([self.grid.features(obs), (x > self.radius).to(obs.dtype), x.clamp(max=1.0)], -1)


def value_features(radius: float = DEFAULTS["cost_radius"]) -> CostAwareFeatures:
    """The recipe's value features (:class:`CostAwareFeatures`)."""
    return CostAwareFeatures(radius)


def behaviour_theta(gains=BEHAVIOUR_GAINS) -> torch.Tensor:
    """``[2 F]`` the family's parameters of the behaviour (logits ``-k/2`` and ``+k/2``)."""
    k = torch.tensor(gains, dtype=torch.float32)
    return torch.cat([-k / 2, k / 2])


def collect(population, theta: torch.Tensor, frames: int, radius: float, seed: int):
    """``frames`` behaviour transitions from a torchrl Collector, in the dataset layout."""
    from torchrl.collectors import Collector

    from safe_cce.data.torchrl_dataset import transitions_from_rollout
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    env = make_env(radius)
    env.set_seed(seed)
    with torch.random.fork_rng(), set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(seed)
        collector = Collector(env, population.actor(theta), frames_per_batch=frames, total_frames=frames)
        batch = next(iter(collector))
        collector.shutdown()
    return transitions_from_rollout(batch)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m recipes.cartpole_cce", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/cartpole_cce"), help="output folder (default: %(default)s)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds of data, search and check (default: 0)")
    p.add_argument("--alpha", type=float, default=DEFAULTS["alpha"], help="cost threshold (default: %(default)s)")
    p.add_argument("--gamma", type=float, default=DEFAULTS["gamma"], help="discount (default: %(default)s)")
    p.add_argument("--cost-radius", type=float, default=DEFAULTS["cost_radius"],
                   help="cost 1 when |x| exceeds this (default: %(default)s)")
    p.add_argument("--frames", type=int, default=DEFAULTS["frames"], help="behaviour transitions (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=DEFAULTS["iterations"], help="CE iterations (default: %(default)s)")
    p.add_argument("--samples", type=int, default=DEFAULTS["samples"], help="samples per CE iteration (default: %(default)s)")
    p.add_argument("--init-std", type=float, default=DEFAULTS["init_std"],
                   help="initial std of the search around the behaviour (default: %(default)s)")
    p.add_argument("--evaluator", default=None, choices=OFFLINE_EVALUATORS,
                   help=f"off-policy evaluator (default: {default_evaluator()})")
    p.add_argument("--certify", type=float, default=0.95, help="level of the held-out check (default: %(default)s)")
    p.add_argument("--holdout-bound", default="auto", choices=HOLDOUT_BOUNDS,
                   help="how a held-out candidate is bounded (OfflineCCEConfig.holdout_bound; default: %(default)s, "
                        "the guarded doubly robust check for these data)")
    p.add_argument("--mc-episodes", type=int, default=DEFAULTS["mc_episodes"],
                   help="Monte Carlo episodes per policy (default: %(default)s)")
    p.add_argument("--mc-steps", type=int, default=DEFAULTS["mc_steps"],
                   help="steps per Monte Carlo episode (gamma^steps negligible; default: %(default)s)")
    add_threads_argument(p)
    p.add_argument("--resume", action="store_true", help="continue the runs in --out from their checkpoints")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv: list[str] | None = None) -> dict:
    args = parser().parse_args(argv)
    for name in ("frames", "iterations", "samples", "mc_episodes", "mc_steps"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} must be >= 1")
    with limited_threads(args.threads):
        return _main(args)


def _main(args) -> dict:
    from tqdm.auto import tqdm

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    evaluator = args.evaluator or default_evaluator()
    population, features, theta_b = policy_family(), value_features(args.cost_radius), behaviour_theta()
    probe = make_env(args.cost_radius)
    runs, rows = {}, []
    for seed in tqdm(args.seeds, desc="seeds", disable=args.no_progress):
        data = collect(population, theta_b, args.frames, args.cost_radius, seed)
        config = OfflineCCEConfig(seed=seed, iterations=args.iterations, samples=args.samples, init_std=args.init_std,
                                  evaluator=evaluator, certify=args.certify, holdout_bound=args.holdout_bound)
        res = run_offline_cce(probe, data, population, features, out / f"seed_{seed}", config=config,
                              gamma=args.gamma, thresholds=[args.alpha], theta0=theta_b, fallback=theta_b,
                              resume=args.resume, progress=not args.no_progress)
        checks = {}
        for name, theta in (("returned", res["theta"]), ("behaviour", theta_b)):
            # a fresh vector env per check: torchrl resets only the finished copies of a used one
            mc = episode_returns(make_env(args.cost_radius, num_envs=args.mc_episodes), population.actor(theta), gamma=args.gamma, steps=args.mc_steps,
                                 seed=1000 + seed)
            checks[name] = mc
            cert = res["certificate"] or {}
            rows.append({"seed": seed, "policy": name, "mc_value": mc["value_mean"], "mc_value_se": mc["value_se"],
                         "mc_constraint": mc["constraint_mean"][0], "mc_constraint_se": mc["constraint_se"][0],
                         "estimate_value": cert.get("value_estimate") if name == "returned" else None,
                         "estimate_constraint": (cert.get("constraint_estimate") or [None])[0] if name == "returned" else None,
                         "certified": res["certified"] if name == "returned" else None,
                         "choice": res["returned"] if name == "returned" else "behaviour"})
        ret, beh = checks["returned"], checks["behaviour"]
        runs[seed] = {"claim": res["claim"], "certified": res["certified"], "returned": res["returned"],
                      "monte_carlo": checks,
                      "mc_feasible": ret["constraint_mean"][0] <= args.alpha,
                      "mc_value_vs_behaviour": ret["value_mean"] - beh["value_mean"],
                      "final_estimate": res["final_estimate"], "certificate": res["certificate"],
                      "wall_seconds": res["wall_seconds"]}
    with open(out / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    _plot(out / "cartpole_cce.png", runs, args.alpha)
    summary = {"settings": {**vars(args), "out": str(out), "evaluator": evaluator,
                            "behaviour_gains": list(BEHAVIOUR_GAINS), "obs_high": list(OBS_HIGH)},
               "runs": {str(k): v for k, v in runs.items()}, "wall_seconds": time.perf_counter() - started}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    report(summary, args.alpha)
    return summary


def _plot(path: Path, runs: dict, alpha: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seeds = list(runs)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for ax, key, label in ((axes[0], "value", "V (Monte Carlo)"), (axes[1], "constraint", "G (Monte Carlo)")):
        for j, name in enumerate(("returned", "behaviour")):
            mean = [runs[s]["monte_carlo"][name][f"{key}_mean"] for s in seeds]
            se = [runs[s]["monte_carlo"][name][f"{key}_se"] for s in seeds]
            mean = [m[0] if isinstance(m, list) else m for m in mean]
            se = [e[0] if isinstance(e, list) else e for e in se]
            ax.errorbar([i + 0.15 * (2 * j - 1) for i in range(len(seeds))], mean, yerr=se, fmt="o", capsize=3,
                        label=name)
        if key == "constraint":
            ax.axhline(alpha, color="k", linestyle="--", linewidth=1, label="alpha")
        ax.set_xticks(range(len(seeds)), [f"seed {s}" for s in seeds])
        ax.set_ylabel(label)
        ax.legend(fontsize=8)
    fig.suptitle("Offline CCE on CartPole-v1 (cost |x| > 0.1): returned policy vs behaviour")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def report(summary: dict, alpha: float) -> None:
    """Print one line per seed: the claim and the Monte Carlo check."""
    print(f"[cartpole_cce] evaluator {summary['settings']['evaluator']}, alpha {alpha}, "
          f"gamma {summary['settings']['gamma']}; Monte Carlo over {summary['settings']['mc_episodes']} episodes:")
    for seed, run in summary["runs"].items():
        r, b = run["monte_carlo"]["returned"], run["monte_carlo"]["behaviour"]
        print(f"  seed {seed}: returned {run['returned']:<18s} V = {r['value_mean']:.3f} +- {r['value_se']:.3f}, "
              f"G = {r['constraint_mean'][0]:.3f} +- {r['constraint_se'][0]:.3f} "
              f"(behaviour V = {b['value_mean']:.3f}, G = {b['constraint_mean'][0]:.3f}); {run['claim']}")
    print(f"  wall time {summary['wall_seconds']:.1f} s")
