"""Factories shared by the test modules (conftest.py turns some into fixtures).

``pytest`` puts this folder on ``sys.path`` (``pythonpath`` in pyproject.toml), so a test module
imports them by name: ``from factories import small_trajectory_problem``.
"""
from __future__ import annotations

import torch

F64 = torch.float64


def uniform_problem(benchmark: str, steps: int, *, seed: int = 0, **env_kwargs):
    """``(env, population, dataset)``: a batched finite benchmark, a softmax population over one-hot
    features, and ``steps`` uniform-behaviour steps of every copy collected with ``seed``."""
    import safe_cce_envs as envs
    from safe_cce.data import UniformBehaviour, collect
    from safe_cce.modules import OneHotFeatures, SoftmaxPopulation

    env = envs.make(benchmark, **env_kwargs)
    population = SoftmaxPopulation(OneHotFeatures(env.num_states), env.num_actions)
    return env, population, collect(env, UniformBehaviour(env.num_actions), steps, seed=seed)


def small_trajectory_problem(T=240, m=5, N=3, C=3, seed=3, zeros=True, one_hot=False):
    """Random features (dense Gaussian or one-hot), signals, ratios with exact zeros, starts."""
    g = torch.Generator().manual_seed(seed)
    if one_hot:
        s = torch.randint(0, m, (T + 1,), generator=g)
        eye = torch.eye(m, dtype=F64)
        phi, nphi = eye[s[:-1]], eye[s[1:]]
    else:
        phi = torch.randn(T, m, generator=g, dtype=F64)
        nphi = torch.randn(T, m, generator=g, dtype=F64)
    sig = torch.randn(T, C, generator=g, dtype=F64)
    eta = 2 * torch.rand(N, T, generator=g, dtype=F64)
    if zeros:
        eta[torch.rand(N, T, generator=g) < 0.1] = 0.0
    starts = torch.rand(T, generator=g) < 0.03
    return phi, nphi, sig, eta, starts


def step_with_actions(env, actions, *, seed: int, keys) -> "TensorDict":
    """``[B, T]`` of the ``("next", key)`` entries of ``env`` stepped (with resets) through ``actions [B, T]``."""
    env.set_seed(seed)
    td, out = env.reset(), []
    for t in range(actions.shape[1]):
        td["action"] = actions[:, t]
        step, td = env.step_and_maybe_reset(td)
        out.append(step["next"].select(*keys, strict=False))
    return torch.stack(out, 1)


def random_cmdp(S=5, A=2, seed=0):
    """A random CMDP ``{P [S, A, S], r [S, A], c [S, A], p_end}``: every step ends the episode with chance p_end."""
    g = torch.Generator().manual_seed(seed)
    P = torch.rand(S, A, S, generator=g, dtype=F64) ** 3
    return {"P": P / P.sum(-1, keepdim=True), "r": 3 * torch.rand(S, A, generator=g, dtype=F64),
            "c": (torch.rand(S, A, generator=g, dtype=F64) > 0.6).to(F64), "p_end": 0.1}


def exact_values(m, pi, gamma):
    """V and G of policy tables pi [N, S, A] from state 0 (end with probability p_end after a step)."""
    S = pi.shape[1]
    P_pi = torch.einsum("nsa,sat->nst", pi, m["P"]) * (1 - m["p_end"])
    sig = torch.stack([torch.einsum("nsa,sa->ns", pi, m["r"]), torch.einsum("nsa,sa->ns", pi, m["c"])], -1)
    return torch.linalg.solve(torch.eye(S, dtype=F64) - gamma * P_pi, sig)[:, 0]


def simulate(m, mu, episodes, g, horizon=40):
    """Behaviour episodes ``mu [S, A]`` in the dataset layout (rewards with noise), trajectory after trajectory."""
    S, A = mu.shape
    s = torch.zeros(episodes, dtype=torch.long)  # every episode starts in state 0
    alive = torch.ones(episodes, dtype=torch.bool)
    steps = []
    for t in range(horizon):
        a = torch.multinomial(mu[s], 1, generator=g)[:, 0]
        s2 = torch.multinomial(m["P"][s, a], 1, generator=g)[:, 0]
        end = torch.rand(episodes, generator=g, dtype=F64) < m["p_end"]
        r = m["r"][s, a] + 0.5 * torch.randn(episodes, generator=g, dtype=F64)
        steps.append((alive.clone(), s, a, s2, r, m["c"][s, a], end, t))
        alive &= ~end
        s = s2
    keep = torch.stack([x[0] for x in steps], 1)  # [E, H] trajectory-major after flattening
    col = lambda k: torch.stack([x[k] for x in steps], 1)[keep]  # noqa: E731
    t = torch.tensor([x[7] for x in steps]).expand(episodes, -1)[keep]
    end = col(6)
    trunc = (t == horizon - 1) & ~end
    n = int(keep.sum())
    from tensordict import TensorDict

    return TensorDict({
        "observation": col(1), "action": col(2), "is_init": t == 0, "behaviour_prob": mu[col(1), col(2)].float(),
        "next": {"observation": col(3), "reward": col(4).float()[:, None], "cost": col(5).float()[:, None],
                 "terminated": end[:, None], "truncated": trunc[:, None], "done": (end | trunc)[:, None]},
    }, batch_size=[n])


def all_paths(S, A, L, initial, behaviour, transition, stop):
    """Every path of at most ``L`` steps of a small MDP under ``behaviour [S, A]``: ``(probability, states, actions)``
    each; a step ends with chance ``stop [S, A]``, and the ``L``-th is cut by the time limit whatever follows."""
    out = []

    def extend(prob, states, actions):
        s = states[-1]
        for a in range(A):
            p = prob * behaviour[s, a]
            done_here = p * stop[s, a]
            if len(actions) + 1 == L:  # the time limit cuts the path whatever follows
                out.append((p, states, actions + [a]))
                continue
            out.append((done_here, states, actions + [a]))
            for s2 in range(S):
                extend(p * (1 - stop[s, a]) * transition[s, a, s2], states + [s2], actions + [a])

    for s0 in range(S):
        extend(initial[s0], [s0], [])
    return out


def path_mdp(seed: int, S: int = 3, A: int = 2, L: int = 4) -> dict:
    """A random ``S``-state, ``A``-action MDP with termination chances per pair and a time limit of ``L`` steps,
    every path of it (:func:`all_paths`) and their rows laid end to end: ``initial``, ``behaviour``,
    ``transition``, ``stop``, ``paths``, ``prob [P]`` (each path's behaviour probability), ``traj``, ``step``,
    ``s_of``, ``a_of`` ``[T]`` (each row's path, step, state and action) and ``g``, the generator, for more draws."""
    g = torch.Generator().manual_seed(seed)
    initial = torch.softmax(torch.randn(S, generator=g, dtype=F64), 0)
    behaviour = torch.softmax(torch.randn(S, A, generator=g, dtype=F64), -1)
    transition = torch.softmax(torch.randn(S, A, S, generator=g, dtype=F64), -1)
    stop = torch.rand(S, A, generator=g, dtype=F64) * 0.5
    paths = all_paths(S, A, L, initial, behaviour, transition, stop)
    return {"initial": initial, "behaviour": behaviour, "transition": transition, "stop": stop, "paths": paths,
            "prob": torch.tensor([float(p) for p, _, _ in paths], dtype=F64),
            "traj": torch.cat([torch.full((len(a),), i) for i, (_, _, a) in enumerate(paths)]),
            "step": torch.cat([torch.arange(len(a)) for _, _, a in paths]),
            "s_of": torch.tensor([s for _, st, a in paths for s in st[: len(a)]]),
            "a_of": torch.tensor([x for _, _, a in paths for x in a]), "g": g}


def frozen_lake_rare_cost(seed: int, frames: int, cell: int = 3):
    """FrozenLake-v1 (4x4, slippery) with a cost of 1 on entering ``cell`` (rare under the near-greedy
    behaviour), as a TorchRL user builds it (``GymEnv``, a ``UnaryTransform`` cost), and ``frames``
    transitions of that behaviour from torchrl's ``Collector`` (env and torch seeded with ``seed``).

    Returns:
        a namespace: ``model`` (gymnasium's exact table, start in cell 0, gamma 0.95), ``population``
        (softmax over one-hot states), ``theta`` (the behaviour's parameters), ``behaviour`` ([16, 4]),
        ``make_env`` (a fresh env), ``data`` (the collector's batch) and ``exact`` (``[16, 4]`` table ->
        :func:`~safe_cce.cmdp.exact.evaluate_policy` of it, the absorbing state uniform).
    """
    from types import SimpleNamespace

    import gymnasium as gym
    from torchrl.collectors import Collector
    from torchrl.envs import Compose, GymEnv, InitTracker, TransformedEnv, UnaryTransform

    from safe_cce.cmdp.exact import evaluate_policy
    from safe_cce.cmdp.solvers import value_iteration
    from safe_cce.cmdp.toy_text import toy_text_model
    from safe_cce.modules import OneHotFeatures, SoftmaxPopulation

    model = toy_text_model(gym.make("FrozenLake-v1").unwrapped.P, lambda s: float(s == cell),
                           torch.eye(16, dtype=F64)[0], 0.95)
    population = SoftmaxPopulation(OneHotFeatures(16), 4)
    best = value_iteration(model, model.reward).policy[:16].argmax(-1)
    theta = torch.zeros(4, 16)
    theta[best, torch.arange(16)] = 2.5
    theta = theta.reshape(-1)

    def make_env():
        return TransformedEnv(GymEnv("FrozenLake-v1", categorical_action_encoding=True), Compose(
            InitTracker(), UnaryTransform(in_keys=["observation"], out_keys=["cost"],
                                          fn=lambda o: (o == cell).float().unsqueeze(-1))))

    env = make_env()
    env.set_seed(seed)
    torch.manual_seed(seed)
    collector = Collector(env, population.actor(theta), frames_per_batch=frames, total_frames=frames)
    data = next(iter(collector))
    collector.shutdown()

    def exact(table16: torch.Tensor):
        return evaluate_policy(model, torch.cat([table16.double(), torch.full((1, 4), 0.25, dtype=F64)]))

    return SimpleNamespace(model=model, population=population, theta=theta,
                           behaviour=population.probs_table(theta[None], 16)[0].double(), make_env=make_env,
                           data=data, exact=exact)
