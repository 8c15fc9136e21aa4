"""LSTDQ's estimates against the truth on three gymnasium problems the library did not write.

    python -m benchmarks.lstdq_accuracy --problem frozenlake --seeds 0 1 2 3 4
    python -m benchmarks.lstdq_accuracy --problem cartpole --features rbf3q --correction none doubly_robust
    python -m benchmarks.lstdq_accuracy --problem pendulum --features rbf3p --correction doubly_robust

(``python -m`` from the repository root, so the checkout's ``safe_cce`` is the one imported.)

Each seed collects behaviour data the way a TorchRL user would: ``GymEnv`` with a cost written by
a ``Transform`` (``CostFromObservation``), ``InitTracker`` for the trajectory starts, a softmax
behaviour (a library ``SoftmaxPopulation`` member as a ``ProbabilisticActor``, which records
``action_log_prob``) driven by torchrl's ``Collector``. It then draws 20 target policies near the
behaviour (its parameters plus N(0, --spread^2) noise), estimates their V and G with one
:class:`~safe_cce.prediction.LSTDQEvaluator` call, and compares with the truth:

* FrozenLake-v1 4x4, slippery: cost 1 on entering cell 6 or 10, gamma 0.95, one-hot state
  features (``GymEnv(categorical_action_encoding=True)`` gives state and action indices). The truth is the exact evaluation on gymnasium's own transition table
  (``env.unwrapped.P``; its Monte Carlo cross-check is printed too).
* CartPole-v1: cost 1 while ``|x| > 0.1`` (on the next observation), gamma 0.95. The truth is
  Monte Carlo with gymnasium's vectorised CartPole (``--mc-episodes`` per policy, its standard
  error printed; returns cut at 300 steps, gamma^300 < 1e-6). State features, by construction
  over the observation box ``[+-2.4, +-3, +-0.21, +-3.5]``: ``rbf3`` / ``rbf4`` (Gaussian grid of
  3^4 / 4^4 centres, width the spacing, plus a constant), ``poly2`` (powers up to 2 per
  coordinate), ``cheb3`` (Chebyshev up to 3 per coordinate), ``poly2x`` (all monomials of degree
  <= 2, cross terms included); or over the data's own range (1st to 99th percentile of each
  coordinate): ``rbf3q``, ``rbf4q``, ``rbf5x3q`` (5 centres on x, 3 on the others), ``poly2xq``.

* Pendulum-v1 (continuous state; its torque discretised by torchrl's ``ActionDiscretizer`` into 5
  levels), cost 1 on every step that ends turning faster than 1.5 rad/s, gamma 0.95, the behaviour
  and policy family of ``benchmarks/pendulum_certified.py``, 40,000 transitions from 8 gymnasium
  copies; value features ``rbf3p`` (an RBF 3^3 grid over ``(cos th, sin th, th')``). The truth is
  Monte Carlo of gymnasium's own dynamics written out batched in torch (``pendulum_truth``: all
  policies' episodes at once, returns cut at 120 steps; checked against torchrl rollouts of the
  real env in the printed line of policy 0).

``--correction`` runs :class:`~safe_cce.prediction.LSTDQEvaluator` as it is (``none``) and/or
with ``correction="doubly_robust"`` (the LSTDQ fit as the control variate of a per-decision
importance-weighted estimate, unbiased whatever the features; its std is that of a mean over
trajectories). ``--cache DIR`` keeps each seed's collected data (keyed by problem, frames and seed).

Per policy it prints the estimate, the truth (with its standard error), the relative error and
whether ``1.96 std`` (the evaluator's bootstrap std) covers the error; per seed the share within
10% and the coverage count; at the end the mean and worst over the seeds.
"""
from __future__ import annotations

import argparse
import itertools
import math
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Unbounded
from torchrl.envs import GymEnv, InitTracker, TransformedEnv
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_cce.modules.features import ChebyshevFeatures, OneHotFeatures, PolynomialFeatures, RadialBasisFeatures, StateFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction import LSTDQEvaluator, TabularEvaluator

GAMMA = 0.95
CART_LOW = [-2.4, -3.0, -0.21, -3.5]
CART_HIGH = [2.4, 3.0, 0.21, 3.5]


class CostFromObservation(Transform):
    """Writes ``("next", "cost")`` ``[1]`` = ``fn(next observation)``: the user's cost, as a transform."""

    def __init__(self, fn):
        super().__init__(in_keys=["observation"], out_keys=["cost"])
        self.fn = fn

    def _step(self, tensordict, next_tensordict):
        next_tensordict.set("cost", self.fn(next_tensordict.get("observation")).float().unsqueeze(-1))
        return next_tensordict

    def _reset(self, tensordict, tensordict_reset):
        # an observation-spec entry must be there after a reset too: no cost before the first step
        tensordict_reset.set("cost", torch.zeros(*tensordict_reset.batch_size, 1))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec):
        observation_spec["cost"] = Unbounded(shape=(*observation_spec.shape, 1), dtype=torch.float32)
        return observation_spec


class AllMonomials(StateFeatures):
    """All monomials of degree <= ``degree`` of the observation scaled to ``[-1, 1]`` (cross terms too)."""

    def __init__(self, degree: int, low, high):
        super().__init__()
        self.scaler = PolynomialFeatures(1, low=low, high=high)
        D = len(low)
        self.terms = [c for k in range(degree + 1) for c in itertools.combinations_with_replacement(range(D), k)]
        self.dim = len(self.terms)

    def features(self, obs):
        x = self.scaler.scale(obs)
        cols = [torch.ones_like(x[..., 0])] + [x[..., list(c)].prod(-1) for c in self.terms[1:]]
        return torch.stack(cols, -1)


class Concatenated(StateFeatures):
    """The features of several maps side by side."""

    def __init__(self, *maps: StateFeatures):
        super().__init__()
        self.maps = list(maps)
        self.dim = sum(m.dim for m in maps)

    def features(self, obs):
        return torch.cat([m.features(obs) for m in self.maps], -1)


class CostRegion(StateFeatures):
    """1{|x| > 0.1}: whether the state itself lies where the cost is paid (from the cost's definition)."""

    dim = 1

    def features(self, obs):
        return (obs[..., :1].abs() > 0.1).float()


def cart_features(name: str, data: TensorDict) -> StateFeatures:
    """A CartPole feature set; ``...q`` ones span the data's own range (1st to 99th percentile per coordinate)."""
    obs = torch.cat([data["observation"], data["next", "observation"]]).double()
    data_box = {"low": torch.quantile(obs, 0.01, 0).float(), "high": torch.quantile(obs, 0.99, 0).float()}
    box = {"low": CART_LOW, "high": CART_HIGH}
    return {"rbf3": lambda: RadialBasisFeatures(3, **box), "rbf4": lambda: RadialBasisFeatures(4, **box),
            "poly2": lambda: PolynomialFeatures(2, **box), "cheb3": lambda: ChebyshevFeatures(3, **box),
            "poly2x": lambda: AllMonomials(2, CART_LOW, CART_HIGH),
            "rbf3q": lambda: RadialBasisFeatures(3, **data_box), "rbf4q": lambda: RadialBasisFeatures(4, **data_box),
            "rbf5x3q": lambda: RadialBasisFeatures([5, 3, 3, 3], **data_box),
            "poly2xq": lambda: AllMonomials(2, data_box["low"].tolist(), data_box["high"].tolist()),
            "rbf3q+cost": lambda: Concatenated(RadialBasisFeatures(3, **data_box), CostRegion()),
            "rbf3q+x": lambda: Concatenated(RadialBasisFeatures(3, **data_box), x_grid()),
            "poly2xq+cost": lambda: Concatenated(AllMonomials(2, data_box["low"].tolist(), data_box["high"].tolist()),
                                                 CostRegion())}[name]()


def x_grid() -> StateFeatures:
    """Gaussian bumps on x alone, spaced 0.1 over [-0.5, 0.5] (the cost's own scale), no constant."""
    from safe_cce.modules.features import SelectedFeatures

    return SelectedFeatures(RadialBasisFeatures(11, low=[-0.5], high=[0.5], bias=False), dims=[0])


def make_env(problem: str, seed: int):
    if problem == "pendulum":
        from benchmarks.pendulum_certified import copy_seed, make_env as pendulum_env

        env = pendulum_env(8)
        env.set_seed(copy_seed(seed, 8))  # seeds that share no gymnasium copy
        return env
    if problem == "frozenlake":
        base = GymEnv("FrozenLake-v1", map_name="4x4", is_slippery=True, categorical_action_encoding=True)
        cost = CostFromObservation(lambda o: (o == 6) | (o == 10))  # entering cell 6 or 10 (a state index)
    else:
        base = GymEnv("CartPole-v1", categorical_action_encoding=True)
        cost = CostFromObservation(lambda o: (o[..., 0].abs() > 0.1))
    env = TransformedEnv(base, cost)
    env.append_transform(InitTracker())
    env.set_seed(seed)
    return env


def behaviour_theta(problem: str, pop: SoftmaxPopulation) -> torch.Tensor:
    """The behaviour's parameters ``[A, F]``: a reasonable policy kept soft so every action is taken."""
    if problem == "pendulum":
        from benchmarks.pendulum_certified import behaviour_theta as pendulum_theta

        return pendulum_theta()
    if problem == "frozenlake":
        # logit 1.5 on the action of the optimal policy (value iteration on gymnasium's table): p ~ 0.6
        best = optimal_actions()
        theta = torch.zeros(4, 16)
        theta[best, torch.arange(16)] = 1.5
        return theta.reshape(-1)
    # CartPole, features [1, x, v, angle, angular velocity] scaled: push towards the side the pole falls to
    theta = torch.zeros(2, 5)
    theta[1, 3], theta[1, 4] = 1.0, 1.0
    theta[0] = -theta[1]
    return theta.reshape(-1)


def to_transitions(batch: TensorDict) -> TensorDict:
    """The collector's data in the library's layout (the glue issue 21's data-in step will absorb)."""
    if batch.dim() == 2:  # copies x time: the library's own reader keeps each copy's trajectories whole
        from safe_cce.pipelines.offline_cce import offline_transitions

        return offline_transitions(batch)
    batch = batch.reshape(-1)
    T = batch.shape[0]
    return TensorDict({
        "observation": batch["observation"], "action": batch["action"], "is_init": batch["is_init"].reshape(T),
        "behaviour_prob": batch["action_log_prob"].exp(),
        "next": {"observation": batch["next", "observation"], "reward": batch["next", "reward"],
                 "cost": batch["next", "cost"], "terminated": batch["next", "terminated"],
                 "truncated": batch["next", "truncated"], "done": batch["next", "done"]},
    }, batch_size=[T])


def collect(problem: str, pop: SoftmaxPopulation, theta_b: torch.Tensor, frames: int, seed: int) -> TensorDict:
    torch.manual_seed(seed)
    env = make_env(problem, seed)
    if problem == "pendulum":  # one batch: the copies' trajectories are cut by nothing but their ends
        collector = Collector(env, pop.actor(theta_b, env=env), frames_per_batch=frames, total_frames=frames,
                              exploration_type=ExplorationType.RANDOM)
    else:
        collector = Collector(env, pop.actor(theta_b), frames_per_batch=min(frames, 5000), total_frames=frames,
                              exploration_type=ExplorationType.RANDOM)
    data = torch.cat([to_transitions(b) for b in collector])
    collector.shutdown()
    return data


# ------------------------------------------------------------------ truth
def frozenlake_model():
    import gymnasium as gym

    P = gym.make("FrozenLake-v1", map_name="4x4", is_slippery=True).unwrapped.P
    S, A = 16, 4
    T, R, C, D = (np.zeros((S, A, S)), np.zeros((S, A)), np.zeros((S, A)), np.zeros((S, A, S)))
    for s in range(S):
        for a in range(A):
            for p, s2, r, done in P[s][a]:
                R[s, a] += p * r
                C[s, a] += p * (s2 in (6, 10))
                (D if done else T)[s, a, s2] += p
    return T, R, C


def optimal_actions() -> torch.Tensor:
    T, R, _ = frozenlake_model()
    V = np.zeros(16)
    for _ in range(2000):
        V = (R + GAMMA * T @ V).max(1)
    return torch.as_tensor((R + GAMMA * T @ V).argmax(1))


def frozenlake_truth(pi: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Exact V and G from state 0 of policy tables ``[N, 16, 4]`` on gymnasium's transition table."""
    T, R, C = frozenlake_model()
    out = []
    for table in pi.double().numpy():
        P_pi = np.einsum("sa,sat->st", table, T)
        sig = np.stack([(table * R).sum(1), (table * C).sum(1)], 1)
        out.append(np.linalg.solve(np.eye(16) - GAMMA * P_pi, sig)[0])
    out = np.array(out)
    return out, np.zeros_like(out)


def frozenlake_mc(table: np.ndarray, episodes: int, seed: int) -> np.ndarray:
    """Monte Carlo V and G of one policy table with gymnasium's own env (a check of the exact truth)."""
    import gymnasium as gym

    env = gym.make("FrozenLake-v1", map_name="4x4", is_slippery=True)
    rng = np.random.default_rng(seed)
    table = table / table.sum(1, keepdims=True)
    totals = np.zeros((episodes, 2))
    for e in range(episodes):
        s, _ = env.reset(seed=int(rng.integers(2**31)))
        disc = 1.0
        for _ in range(100):
            a = rng.choice(4, p=table[s])
            s, r, term, trunc, _ = env.step(a)
            totals[e] += disc * np.array([r, s in (6, 10)])
            disc *= GAMMA
            if term or trunc:
                break
    return totals


def cartpole_truth(pop: SoftmaxPopulation, theta: torch.Tensor, episodes: int, seed: int, steps: int = 300):
    """Monte Carlo V and G (and their standard errors) of every policy with gymnasium's vectorised CartPole."""
    from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

    N = theta.shape[0]
    env = CartPoleVectorEnv(num_envs=N * episodes, max_episode_steps=10_000)
    obs, _ = env.reset(seed=seed)
    g = torch.Generator().manual_seed(seed)
    alive = np.ones(N * episodes, bool)
    totals = np.zeros((N * episodes, 2))
    member = torch.arange(N).repeat_interleave(episodes)
    for t in range(steps):
        x = torch.as_tensor(obs, dtype=torch.float32)
        logp = pop.log_probs_from(theta, pop.preprocess(x))  # [N, M, A]: every policy on every env
        p = logp.exp()[member, torch.arange(N * episodes)]
        a = torch.multinomial(p, 1, generator=g).squeeze(-1).numpy()
        obs, r, term, trunc, _ = env.step(a)
        totals[:, 0] += alive * GAMMA**t * r
        totals[:, 1] += alive * GAMMA**t * (np.abs(obs[:, 0]) > 0.1)
        alive &= ~(term | trunc)
        if not alive.any():
            break
    per = totals.reshape(N, episodes, 2)
    return per.mean(1), per.std(1, ddof=1) / np.sqrt(episodes)


PENDULUM_TORQUES = (-1.6, -0.8, 0.0, 0.8, 1.6)  # ActionDiscretizer(5)'s midpoints over [-2, 2]


def pendulum_truth(pop: SoftmaxPopulation, theta: torch.Tensor, episodes: int, seed: int, steps: int = 120):
    """Monte Carlo V and G (and their standard errors) of every policy: gymnasium's Pendulum-v1 step
    (``PendulumEnv.step``: g 10, m 1, l 1, dt 0.05, speeds clipped to 8) in float64, all episodes at once;
    starts uniform on ``[-pi, pi] x [-1, 1]`` as its reset; the cost on the next state; gamma^120 < 0.003."""
    N = theta.shape[0]
    g = torch.Generator().manual_seed(seed)
    M = N * episodes
    th = (torch.rand(M, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    thdot = torch.rand(M, generator=g, dtype=torch.float64) * 2 - 1
    torques = torch.tensor(PENDULUM_TORQUES, dtype=torch.float64)
    member = torch.arange(N).repeat_interleave(episodes)
    totals = torch.zeros(M, 2, dtype=torch.float64)
    for t in range(steps):
        obs = torch.stack([th.cos(), th.sin(), thdot], -1).float()
        p = pop.log_probs_from(theta, pop.preprocess(obs)).exp()[member, torch.arange(M)]
        u = torques[torch.multinomial(p, 1, generator=g).squeeze(-1)]
        reward = -(((th + math.pi) % (2 * math.pi) - math.pi) ** 2 + 0.1 * thdot**2 + 0.001 * u**2)
        thdot = (thdot + (3 * 10.0 / 2 * th.sin() + 3.0 * u) * 0.05).clamp(-8.0, 8.0)
        th = th + thdot * 0.05
        totals[:, 0] += GAMMA**t * reward
        totals[:, 1] += GAMMA**t * (thdot.abs() > 1.5).double()
    per = totals.reshape(N, episodes, 2).numpy()
    return per.mean(1), per.std(1, ddof=1) / np.sqrt(episodes)


# ------------------------------------------------------------------ main
def seed_problem(args, seed: int):
    """The data, population, target policies and their truth of one seed (shared by every feature set)."""
    if args.problem == "frozenlake":
        pop = SoftmaxPopulation(OneHotFeatures(16), 4)  # GymEnv(categorical_action_encoding=True): state indices
    elif args.problem == "pendulum":
        from benchmarks.pendulum_certified import policy_family

        pop = policy_family()
    else:
        pop = SoftmaxPopulation(PolynomialFeatures(1, low=CART_LOW, high=CART_HIGH), 2)
    theta_b = behaviour_theta(args.problem, pop)
    t0 = time.perf_counter()
    path = None if args.cache is None else Path(args.cache) / f"{args.problem}-{args.frames}-seed{seed}.pt"
    if path is not None and path.is_file():
        data = torch.load(path, weights_only=False)
    else:
        data = collect(args.problem, pop, theta_b, args.frames, seed)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            torch.save(data, path)
    t_collect = time.perf_counter() - t0
    g = torch.Generator().manual_seed(1000 + seed)
    theta = theta_b + args.spread * torch.randn(args.policies, pop.param_dim, generator=g)
    t0 = time.perf_counter()
    mc = None
    if args.problem == "frozenlake":
        pi = pop.log_probs(theta, torch.arange(16)).exp()
        truth, truth_se = frozenlake_truth(pi)
        mc = frozenlake_mc(pi[0].double().numpy(), args.mc_episodes, seed) if args.mc_check else None
    elif args.problem == "pendulum":
        truth, truth_se = pendulum_truth(pop, theta, args.mc_episodes, seed)
        if args.mc_check:  # the torch copy of the dynamics against torchrl rollouts of gymnasium's env, policy 0
            from benchmarks.pendulum_certified import make_env as pendulum_env
            from safe_cce.pipelines.offline_cce import episode_returns

            check = episode_returns(pendulum_env(1000), pop.actor(theta[0], env=pendulum_env(1)), gamma=GAMMA,
                                    steps=120, seed=seed)
            print(f"  truth check, policy 0: torch copy V {truth[0, 0]:.3f} +- {truth_se[0, 0]:.3f} G "
                  f"{truth[0, 1]:.3f} +- {truth_se[0, 1]:.3f}; gymnasium through torchrl (1000 episodes) V "
                  f"{check['value_mean']:.3f} +- {check['value_se']:.3f} G {check['constraint_mean'][0]:.3f} +- "
                  f"{check['constraint_se'][0]:.3f}")
    else:
        truth, truth_se = cartpole_truth(pop, theta, args.mc_episodes, seed)
    print(f"\nseed {seed}: {data.shape[0]} transitions, {int(data['is_init'].sum())} starts "
          f"(collect {t_collect:.0f} s, truth {time.perf_counter() - t0:.0f} s)")
    if mc is not None:
        m, se = mc.mean(0), mc.std(0, ddof=1) / np.sqrt(len(mc))
        print(f"  truth check, policy 0: exact V {truth[0, 0]:.4f} G {truth[0, 1]:.4f}; Monte Carlo "
              f"({len(mc)} episodes) V {m[0]:.4f} +- {se[0]:.4f}, G {m[1]:.4f} +- {se[1]:.4f}")
    return {"data": data, "pop": pop, "theta": theta, "truth": truth, "truth_se": truth_se}


def evaluate(args, prob: dict, seed: int, features_name: str, correction: str) -> dict:
    pop, theta, truth, truth_se = prob["pop"], prob["theta"], prob["truth"], prob["truth_se"]
    if args.problem == "frozenlake":
        vfeat = OneHotFeatures(16)
    elif args.problem == "pendulum":
        from benchmarks.pendulum_certified import HIGH

        vfeat = RadialBasisFeatures(3, low=-torch.tensor(HIGH), high=torch.tensor(HIGH))
    else:
        vfeat = cart_features(features_name, prob["data"])
    t0 = time.perf_counter()
    out = LSTDQEvaluator(prob["data"], pop, vfeat, gamma=GAMMA, seed=seed, correction=None if correction == "none" else correction)(theta)
    t_eval = time.perf_counter() - t0
    est = torch.cat([out["value"][:, None], out["constraint"]], 1).numpy()
    std = torch.cat([out["value_std"][:, None], out["constraint_std"]], 1).numpy()
    err = est - truth
    rel = np.abs(err) / np.abs(truth)
    covered = np.abs(err) <= 1.96 * np.sqrt(std**2 + truth_se**2)
    print(f"  seed {seed}, features {features_name}, correction {correction} (d = {pop.num_actions * vfeat.dim}): LSTDQ {t_eval:.2f} s "
          f"for {args.policies} policies")
    if args.problem == "frozenlake":  # the certainty-equivalent estimate and its delta-method std, for reference
        tab = TabularEvaluator(prob["data"], pop, gamma=GAMMA, num_states=16)(theta)
        print(f"  tabular certainty equivalence, policy 0: V {float(tab['value'][0]):.4f} +- "
              f"{float(tab['value_std'][0]):.4f}, G {float(tab['constraint'][0, 0]):.4f} +- "
              f"{float(tab['constraint_std'][0, 0]):.4f}")
    print("   n |   V est    std   truth    se   rel  cov |   G est    std   truth    se   rel  cov | attainable")
    for n in range(args.policies):
        cells = " | ".join(f"{est[n, c]:7.4f} {std[n, c]:6.4f} {truth[n, c]:7.4f} {truth_se[n, c]:5.4f} "
                           f"{rel[n, c]:5.1%} {'y' if covered[n, c] else 'n':>3}" for c in range(2))
        print(f"  {n:2d} | {cells} | {'y' if out['attainable'][n] else 'n'}")
    res = {"within_V": int((rel[:, 0] <= 0.1).sum()), "within_G": int((rel[:, 1] <= 0.1).sum()),
           "cov_V": int(covered[:, 0].sum()), "cov_G": int(covered[:, 1].sum()),
           "max_rel_V": float(rel[:, 0].max()), "max_rel_G": float(rel[:, 1].max()),
           "mean_rel_V": float(rel[:, 0].mean()), "mean_rel_G": float(rel[:, 1].mean())}
    print(f"  within 10%: V {res['within_V']}/{args.policies}, G {res['within_G']}/{args.policies}; covered by "
          f"1.96 std: V {res['cov_V']}/{args.policies}, G {res['cov_G']}/{args.policies}; mean |rel err| V "
          f"{res['mean_rel_V']:.1%} G {res['mean_rel_G']:.1%}, worst V {res['max_rel_V']:.1%} G {res['max_rel_G']:.1%}")
    return res


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--problem", choices=("frozenlake", "cartpole", "pendulum"), default="frozenlake")
    p.add_argument("--features", nargs="+", default=["rbf3"],
                   choices=("rbf3", "rbf4", "poly2", "cheb3", "poly2x", "rbf3q", "rbf4q", "rbf5x3q", "poly2xq",
                            "rbf3q+cost", "rbf3q+x", "poly2xq+cost", "rbf3p"),
                   help="CartPole state features (Pendulum: rbf3p, its only set)")
    p.add_argument("--cache", default=None, help="folder to keep each seed's collected data in (reused when there)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--frames", type=int, default=None,
                   help="behaviour transitions (default: 50,000 FrozenLake, 20,000 CartPole, 40,000 Pendulum)")
    p.add_argument("--policies", type=int, default=20)
    p.add_argument("--spread", type=float, default=0.3, help="std of the target policies' parameter noise")
    p.add_argument("--mc-episodes", type=int, default=None,
                   help="Monte Carlo episodes per policy (default: 20,000 FrozenLake check, 4,000 CartPole)")
    p.add_argument("--correction", nargs="+", default=["none"], choices=("none", "doubly_robust", "weighted_doubly_robust"),
                   help="LSTDQEvaluator's corrections to run: none (LSTDQ itself), doubly_robust, weighted_doubly_robust")
    p.add_argument("--no-mc-check", dest="mc_check", action="store_false",
                   help="FrozenLake / Pendulum: skip the truth's cross-check")
    args = p.parse_args(argv)
    args.frames = args.frames or {"frozenlake": 50_000, "cartpole": 20_000, "pendulum": 40_000}[args.problem]
    args.mc_episodes = args.mc_episodes or (20_000 if args.problem == "frozenlake" else 4_000)
    names = {"cartpole": args.features, "frozenlake": ["onehot"], "pendulum": ["rbf3p"]}[args.problem]
    print(f"== {args.problem}, gamma {GAMMA}, {args.frames} transitions, {args.policies} policies "
          f"(behaviour + N(0, {args.spread}^2)), features {names}")
    runs = [(name, corr) for name in names for corr in args.correction]
    rows = {run: [] for run in runs}
    for seed in args.seeds:
        prob = seed_problem(args, seed)
        for name, corr in runs:
            rows[name, corr].append(evaluate(args, prob, seed, name, corr))
    for name, corr in runs:
        print(f"== summary, features {name}, correction {corr}, seeds {args.seeds}")
        for key in ("within_V", "within_G", "cov_V", "cov_G"):
            vals = [r[key] for r in rows[name, corr]]
            print(f"  {key}: per seed {vals}, mean {statistics.mean(vals):.1f}, worst {min(vals)}")
        for key in ("mean_rel_V", "mean_rel_G", "max_rel_V", "max_rel_G"):
            vals = [r[key] for r in rows[name, corr]]
            print(f"  {key}: per seed {[f'{v:.1%}' for v in vals]}, worst {max(vals):.1%}")


if __name__ == "__main__":
    main()
