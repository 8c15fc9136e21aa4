"""The benchmarks of the paper as TorchRL environments with cost keys.

``make(name, **kwargs)`` builds a benchmark by name; ``make(env.config)`` rebuilds one from its
JSON-serialisable config.
"""
from __future__ import annotations

from typing import Any, Mapping

from torchrl.envs import EnvBase

from safe_cce_envs.chain_walk import ChainWalk
from safe_cce_envs.finite import FiniteCMDPEnv
from safe_cce.cmdp.model import CMDPModel
from safe_cce_envs.random_mdp import RandomMDP
from safe_cce_envs.scarce import ScarceCMDP
from safe_cce_envs.threshold import ThresholdMDP
from safe_cce_envs.vehicle.env import StraightPathNavigation, VehicleParams

__all__ = ["CMDPModel", "FiniteCMDPEnv", "RandomMDP", "ChainWalk", "ThresholdMDP", "ScarceCMDP", "StraightPathNavigation",
           "VehicleParams", "make", "BENCHMARKS"]

# every entry but "vehicle" is a FiniteCMDPEnv with an exact model (env.model)
BENCHMARKS: dict[str, type[EnvBase]] = {
    "random_mdp": RandomMDP,
    "chain_walk": ChainWalk,
    "threshold_mdp": ThresholdMDP,
    "scarce_cmdp": ScarceCMDP,
    "vehicle": StraightPathNavigation,
}


def make(name: str | Mapping[str, Any], **kwargs: Any) -> EnvBase:
    """Build a registered benchmark env.

    Args:
        name: a key of :data:`BENCHMARKS`, or a config mapping (such as ``env.config``) whose
            ``"name"`` entry is one; the other entries become keyword arguments.
        **kwargs: constructor arguments; they override entries of a config mapping.

    Returns:
        The environment.

    Examples:
        >>> env = make("threshold_mdp", batch_size=(2,))
        >>> make(env.config).config == env.config
        True
    """
    if isinstance(name, Mapping):
        kwargs = {**{k: v for k, v in name.items() if k != "name"}, **kwargs}
        name = name.get("name")
    if name not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r}; choose one of {sorted(BENCHMARKS)}.")
    return BENCHMARKS[name](**kwargs)
