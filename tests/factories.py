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
