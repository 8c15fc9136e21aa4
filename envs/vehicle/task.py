"""The straight-path task of :class:`~safe_cce_envs.vehicle.env.StraightPathNavigation`, apart from the env.

What the task is, as constants and pure functions: the state layout, the start box and the
feature-scaling ranges; the action grids; the paper's reward and cost; and the checks that turn
the env's constructor settings into a :class:`VehicleParams` and two grids; and the env's
TensorSpecs (the data contract of its docstring). The env class in
:mod:`safe_cce_envs.vehicle.env` wraps them (and re-exports the public names).

Examples:
    >>> len(paper_steering_values()), symmetric_steering_values(0.4, 3)
    (12, [-0.4, 0.0, 0.4])
    >>> params, speeds, steers = check_settings(friction=0.3, steering_grid="paper")
    >>> params.friction, speeds[:3], len(steers)
    (0.3, [1.0, 2.0, 3.0], 12)
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Sequence

import torch
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from safe_cce_envs.vehicle.dynamics import VehicleParams, control_step, vehicle_step

__all__ = [
    "STATE_NAMES",
    "INITIAL_LOW",
    "INITIAL_HIGH",
    "OBSERVATION_LOW",
    "OBSERVATION_HIGH",
    "reward_and_cost",
    "batched_env_step",
    "paper_steering_values",
    "symmetric_steering_values",
    "check_settings",
    "state_vector",
    "make_specs",
]

STATE_NAMES = ("x", "y", "psi", "v_x", "v_y", "r")
# Initial-state box of the paper notes: x = 0, y ~ U(-.25, .25), psi ~ U(-pi/3, pi/3),
# v_x ~ U(0, 1.3), v_y ~ U(-.6, .6), r ~ U(-2, 2).
INITIAL_LOW = (0.0, -0.25, -math.pi / 3, 0.0, -0.6, -2.0)
INITIAL_HIGH = (0.0, 0.25, math.pi / 3, 1.3, 0.6, 2.0)
# Feature-scaling ranges (not limits): 400 steps of 0.1 s at about v_f = 1 m/s cover x in
# [0, 40] m; a controlled car stays within 2 m of the line, turns slower than 5 rad/s and
# slips sideways slower than 2 m/s. Feature maps clamp values outside.
OBSERVATION_LOW = (-5.0, -2.0, -math.pi, -1.0, -2.0, -5.0)
OBSERVATION_HIGH = (50.0, 2.0, math.pi, 5.0, 2.0, 5.0)


def reward_and_cost(y, psi, vx, vy, steer, speed_weight: float, target_speed: float, use_speed: bool):
    """``-|y| - lambda_1 (v - v_f)^2`` and ``max(0, d (sgn y + sgn psi))`` on tensors.

    Args:
        y, psi, vx, vy: state components (tensors of one shape); steer: the steering angle ``d``.
        speed_weight, target_speed: ``lambda_1`` and ``v_f``.
        use_speed: ``v = |(v_x, v_y)|`` if True, else ``v = v_x``.

    Returns:
        ``(reward, cost)``, tensors of the state's shape.

    Examples:
        >>> one = torch.tensor(1.0)
        >>> reward_and_cost(0.5 * one, one, one, 0 * one, 0.2 * one, 0.25, 1.0, True)
        (tensor(-0.5000), tensor(0.4000))
    """
    v = torch.sqrt(vx * vx + vy * vy) if use_speed else vx
    reward = -y.abs() - speed_weight * (v - target_speed) ** 2
    return reward, (steer * (torch.sign(y) + torch.sign(psi))).clamp_min(0.0)


def paper_steering_values() -> list[float]:
    """The paper's literal steering grid ``-5pi/6, -4pi/6, ..., pi`` (12 values) [rad]."""
    return [k * math.pi / 6 for k in range(-5, 7)]


def symmetric_steering_values(max_steer: float = 0.4, num: int = 13) -> list[float]:
    """``num`` evenly spaced steering angles in ``[-max_steer, max_steer]`` [rad].

    With the default odd ``num = 13`` the grid contains 0 and has the paper's resolution of a
    sixth of the range on each side (the paper: ``pi/6`` steps up to ``pi``).
    """
    if num < 2:
        return [0.0]
    # integer numerators make the grid exactly mirror-symmetric (and its middle exactly 0)
    return [max_steer * ((2 * i - (num - 1)) / (num - 1)) for i in range(num)]


def _grid(values: Sequence[float] | torch.Tensor, what: str) -> list[float]:
    out = [float(v) for v in torch.as_tensor(values, dtype=torch.float64).reshape(-1).tolist()]
    if not out or not all(math.isfinite(v) for v in out):
        raise ValueError(f"{what} must be a non-empty sequence of finite numbers, got {values!r}.")
    return out


def check_settings(
    params: VehicleParams | Mapping[str, Any] | None = None,
    *,
    friction: float | None = None,
    horizon: int = 400,
    gamma: float = 0.9,
    reward_speed: str = "speed",
    road_half_width: float | None = None,
    speed_values: Sequence[float] | torch.Tensor | None = None,
    steering_grid: str = "symmetric",
    steering_values: Sequence[float] | torch.Tensor | None = None,
    max_steer: float = 0.4,
) -> tuple[VehicleParams, list[float], list[float]]:
    """Check the env's constructor settings (the arguments of :class:`~safe_cce_envs.vehicle.env.StraightPathNavigation`).

    Returns:
        ``(params, speeds, steers)``: the :class:`VehicleParams` (with ``friction`` applied) and
        the wheel-speed and steering grids as lists of floats.

    Raises:
        TypeError, ValueError: a setting outside its range, with the range in the message.
    """
    if params is None:
        params = VehicleParams()
    elif isinstance(params, Mapping):
        params = VehicleParams(**params)
    elif not isinstance(params, VehicleParams):
        raise TypeError(f"params must be a VehicleParams or a mapping, got {type(params).__name__}.")
    if friction is not None:
        params = dataclasses.replace(params, friction=float(friction))
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be a positive int, got {horizon!r}.")
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"gamma must lie in (0, 1), got {gamma!r}.")
    if reward_speed not in ("speed", "v_x"):
        raise ValueError(f"reward_speed must be 'speed' or 'v_x', got {reward_speed!r}.")
    if road_half_width is not None and not road_half_width > 0:
        raise ValueError(f"road_half_width must be positive or None, got {road_half_width!r}.")
    speeds = _grid(range(1, 11) if speed_values is None else speed_values, "speed_values")
    if min(speeds) < 0:
        raise ValueError(f"speed_values must be >= 0 (the model has no reverse gear), got {speeds}.")
    if steering_values is not None:
        steers = _grid(steering_values, "steering_values")
    elif steering_grid == "paper":
        steers = paper_steering_values()
    elif steering_grid == "symmetric":
        if not 0 < max_steer <= math.pi:
            raise ValueError(f"max_steer must lie in (0, pi], got {max_steer!r}.")
        steers = symmetric_steering_values(max_steer, 13)
    else:
        raise ValueError(f"steering_grid must be 'symmetric' or 'paper', got {steering_grid!r}.")
    return params, speeds, steers


def state_vector(v, what: str, device: torch.device | None = None) -> torch.Tensor:
    """``v`` as a float32 state ``[6]`` on ``device``; ValueError unless 6 finite values."""
    t = torch.as_tensor(v, dtype=torch.float32).reshape(-1).to(device)
    if t.numel() != 6 or not torch.isfinite(t).all():
        raise ValueError(f"{what} must be 6 finite values {STATE_NAMES}, got {v!r}.")
    return t


def make_specs(batch_size: torch.Size, device: torch.device | None, horizon: int, num_actions: int) -> dict[str, Any]:
    """The env's specs by attribute name, in the order the env sets them.

    Returns:
        ``observation_spec``, ``state_spec``, ``action_spec``, ``reward_spec`` (reward and cost)
        and ``done_spec`` for ``batch_size`` cars on ``device``.

    Examples:
        >>> specs = make_specs(torch.Size([2]), None, horizon=400, num_actions=130)
        >>> list(specs), specs["observation_spec"]["observation"].shape, specs["action_spec"].n
        (['observation_spec', 'state_spec', 'action_spec', 'reward_spec', 'done_spec'], torch.Size([2, 6]), 130)
    """
    B, dev = batch_size, device
    obs = {
        "observation": Unbounded(shape=(*B, 6), dtype=torch.float32, device=dev),
        "time_step": Bounded(low=0, high=horizon, shape=(*B, 1), dtype=torch.int64, device=dev),
    }
    # _step reads the car state from its input, so it is env input (state) too, under private keys
    # that transforms of observation / time_step (ExcludeTransform, DTypeCastTransform) leave alone
    private = {"_state": obs["observation"].clone(), "_time_step": obs["time_step"].clone()}
    flag = lambda: Categorical(n=2, shape=(*B, 1), dtype=torch.bool, device=dev)  # noqa: E731
    return {
        "observation_spec": Composite({**obs, **private}, shape=B, device=dev),
        "state_spec": Composite({k: v.clone() for k, v in private.items()}, shape=B, device=dev),
        "action_spec": Categorical(n=num_actions, shape=B, dtype=torch.int64, device=dev),
        "reward_spec": Composite(
            reward=Unbounded(shape=(*B, 1), dtype=torch.float32, device=dev),
            cost=Unbounded(shape=(*B, 1), dtype=torch.float32, device=dev),
            shape=B, device=dev,
        ),
        "done_spec": Composite(done=flag(), terminated=flag(), truncated=flag(), shape=B, device=dev),
    }


def batched_env_step(c, state: torch.Tensor, action: torch.Tensor, time_step: torch.Tensor, horizon: int,
                  speed_weight: float, target_speed: float, use_speed: bool, half_width: float | None,
                  euler: VehicleParams | None = None):
    """The env step of a batch of cars as one function of tensors (what ``compile_dynamics=True`` compiles).

    ``action`` is ``[*B, 4]`` rows ``(wheel speed, cos d, sin d, d)`` of the env's action table;
    ``euler``: the params when they ask for the Euler integrator (RK4 runs on ``c`` otherwise).
    Returns observation, time step, reward, cost, terminated, truncated, done.
    """
    speed, cos_d, sin_d, steer = action.unbind(-1)
    x, y, psi, vx, vy, r = state.unbind(-1)
    reward, cost = reward_and_cost(y, psi, vx, vy, steer, speed_weight, target_speed, use_speed)
    if euler is None:
        x, y, psi, vx, vy, r = control_step(c, x, y, psi, vx, vy, r, speed, cos_d, sin_d)
    else:
        x, y, psi, vx, vy, r = vehicle_step(state, speed, steer, euler).unbind(-1)
    psi = torch.remainder(psi + math.pi, 2 * math.pi) - math.pi
    obs = torch.stack([x, y, psi, vx, vy, r], dim=-1)
    t = time_step + 1
    truncated = t >= horizon
    terminated = torch.zeros_like(truncated) if half_width is None else y.unsqueeze(-1).abs() > half_width
    return obs, t, reward.unsqueeze(-1), cost.unsqueeze(-1), terminated, truncated, terminated | truncated
