"""The benchmarks as registered gymnasium environments, with the constraint cost in ``info``.

``import safe_cce.gym_envs`` registers one id per benchmark of :data:`safe_cce_envs.BENCHMARKS`::

    safe_cce/ThresholdMDP-v0            envs.ThresholdMDP
    safe_cce/ChainWalk-v0               envs.ChainWalk
    safe_cce/RandomMDP-v0               envs.RandomMDP
    safe_cce/StraightPathNavigation-v0  envs.StraightPathNavigation (the "vehicle")

``import safe_cce`` does not import gymnasium (the package import stays light); instead of the
explicit import, gymnasium's ``"module:id"`` form imports this module on demand::

    env = gymnasium.make("safe_cce.gym_envs:safe_cce/ThresholdMDP-v0", horizon=200)

Each env is a thin, unbatched :class:`gymnasium.Env` over the TorchRL env of the benchmark
(``env.unwrapped.torchrl_env``); keyword arguments of ``gymnasium.make`` go to the benchmark's
constructor (``gamma``, ``alpha``, ``horizon``, ``seed``, ...). Spaces and signals:

- finite benchmarks: ``Discrete(S)`` observations (the state index, ``np.int64``);
  the vehicle: ``Box(-inf, inf, (6,), float32)`` ``(x, y, psi, v_x, v_y, r)``;
- ``Discrete(A)`` actions;
- ``info["cost"]``: the ``K`` constraint costs of the step as a float32 array ``[K]`` (also for
  ``K = 1``), the form torchrl's ``default_info_dict_reader("cost")`` reads into
  ``("next", "cost")`` ``[K]`` under ``GymWrapper`` / ``GymEnv``; ``info["costs"]``: the same
  array (the older name); ``info["time_step"]``; ``reset`` returns ``info["thresholds"]`` (alpha);
- ``terminated`` is the benchmark's (False for the infinite-horizon CMDPs), ``truncated``
  rises at the benchmark's ``horizon`` (no extra ``TimeLimit`` is added).

``reset(seed=s)`` seeds the benchmark's own torch generator, so the same seed and actions
give the same trajectory as the TorchRL env after ``set_seed(s)``.
"""
from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

__all__ = ["SafeCCEGymEnv", "GYM_IDS", "register_envs"]

# id -> benchmark name (kept static so registration does not import the envs package)
GYM_IDS: dict[str, str] = {
    "safe_cce/ThresholdMDP-v0": "threshold_mdp",
    "safe_cce/ChainWalk-v0": "chain_walk",
    "safe_cce/RandomMDP-v0": "random_mdp",
    "safe_cce/StraightPathNavigation-v0": "vehicle",
}


class SafeCCEGymEnv(gymnasium.Env):
    """One benchmark of this library as an unbatched gymnasium env with ``info["cost"]``.

    Args:
        benchmark: a name of :data:`safe_cce_envs.BENCHMARKS` (``"threshold_mdp"``, ``"vehicle"``, ...).
        render_mode: only ``None`` (the benchmarks do not render).
        **env_kwargs: constructor arguments of the benchmark (``batch_size`` is not allowed:
            gymnasium envs are unbatched; use the TorchRL env for batches).

    Examples:
        >>> import gymnasium, safe_cce.gym_envs
        >>> env = gymnasium.make("safe_cce/ThresholdMDP-v0")
        >>> obs, info = env.reset(seed=0)
        >>> obs, reward, terminated, truncated, info = env.step(1)
        >>> float(reward), info["cost"]
        (10.0, array([5.], dtype=float32))
    """

    metadata = {"render_modes": []}

    def __init__(self, benchmark: str, render_mode: str | None = None, **env_kwargs: Any) -> None:
        import safe_cce_envs as envs

        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} is not supported: the safe_cce benchmarks do not render.")
        if "batch_size" in env_kwargs:
            raise ValueError(
                "gymnasium envs are unbatched: drop batch_size (use envs.make(..., batch_size=[B]) "
                "for a batched TorchRL env, or gymnasium.vector for vectorised gymnasium envs)."
            )
        self.render_mode = None
        self.benchmark = benchmark
        self.torchrl_env = envs.make(benchmark, **env_kwargs)
        env = self.torchrl_env
        self.finite = isinstance(env, envs.FiniteCMDPEnv)
        if self.finite:
            self.observation_space = spaces.Discrete(env.num_states)
        else:
            shape = tuple(env.observation_spec["observation"].shape)
            self.observation_space = spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32)
        self.action_space = spaces.Discrete(env.num_actions)
        self.num_constraints = int(env.num_constraints)
        self.thresholds = env.thresholds.detach().cpu().numpy().astype(np.float32)
        self.gamma = float(env.gamma)
        self._td = None

    def _obs(self, td) -> Any:
        obs = td.get("observation")
        if self.finite:
            return np.int64(obs.item())
        return obs.detach().cpu().numpy().astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; ``seed`` seeds the benchmark's generator (``options`` is unused)."""
        super().reset(seed=seed)
        if seed is not None:
            self.torchrl_env.set_seed(int(seed))
        self._td = self.torchrl_env.reset()
        info = {"time_step": 0, "thresholds": self.thresholds.copy()}
        return self._obs(self._td), info

    def step(self, action):
        """One step: ``(obs, reward, terminated, truncated, info)`` with ``info["cost"]``."""
        if self._td is None:
            raise RuntimeError("call reset() before step().")
        if not self.action_space.contains(action):
            try:
                ok = int(action) == action and self.action_space.contains(int(action))
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ValueError(
                    f"action {action!r} is not in the action space Discrete({self.action_space.n}): "
                    f"pass an integer in [0, {self.action_space.n})."
                )
        td = self._td.clone(False)
        td.set("action", torch.tensor(int(action), dtype=torch.int64, device=self.torchrl_env.device))
        nxt = self.torchrl_env.step(td).get("next")
        cost = nxt.get("cost").detach().cpu().numpy().astype(np.float32).reshape(-1)
        reward = float(nxt.get("reward").item())
        terminated = bool(nxt.get("terminated").item())
        truncated = bool(nxt.get("truncated").item())
        self._td = nxt.exclude("reward", "cost")
        info = {
            "cost": cost.copy(),
            "costs": cost,
            "time_step": int(nxt.get("time_step").item()),
        }
        return self._obs(nxt), reward, terminated, truncated, info

    def close(self) -> None:
        self._td = None


def register_envs() -> list[str]:
    """Register every benchmark with gymnasium (idempotent); returns the ids."""
    for env_id, name in GYM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="safe_cce.gym_envs:SafeCCEGymEnv",
                               kwargs={"benchmark": name}, disable_env_checker=False)
    return list(GYM_IDS)


register_envs()
