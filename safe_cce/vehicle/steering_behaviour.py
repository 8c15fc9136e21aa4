"""A feedback steering controller as a behaviour policy mu for the vehicle (beside the tabular,
uniform and population behaviours of :mod:`safe_cce.data.dataset`).

:class:`SteeringControllerBehaviour` is called like the other behaviours (``mu(obs) -> [..., A]``
probabilities) and is a TorchRL actor through :meth:`~SteeringControllerBehaviour.actor`;
:func:`noiseless` gives the same controller without its exploration noise (a Fig. 9 baseline).
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor

__all__ = ["SteeringControllerBehaviour", "noiseless", "NOISELESS_EPSILON"]

# indices into the vehicle observation (x, y, psi, v_x, v_y, r)
_Y, _PSI, _R = 1, 2, 5
# the "noiseless" controller: practically all mass on the grid action nearest the command
NOISELESS_EPSILON, _NARROW = 1e-6, 1e-3


class SteeringControllerBehaviour:
    """A feedback steering controller at the target speed, softened and mixed with uniform.

    The controller steers ``u(s) = clamp(-k_y y - k_psi psi - k_r r, d_min, d_max)`` toward the
    line and drives at the target speed. Over the grid actions ``(speed i, steering j)``::

        mu(i, j | s) = (1 - epsilon) p_v(i) p_d(j | s) + epsilon / A
        p_d(j | s) ~ exp(-(d_j - u(s))^2 / (2 steer_width^2)),  p_v(i) ~ exp(-(v_i - v_f)^2 / (2 speed_width^2))

    so mu puts most of its mass near the controller's action (data that is informative about
    good policies) and at least ``epsilon / A`` on every action (any softmax target policy is
    covered; the importance ratios are at most ``A / epsilon``).

    Args:
        speed_values: ``[Ns]`` wheel-speed grid [m/s] (``env.speed_values``).
        steering_values: ``[Nd]`` steering grid [rad] (``env.steering_values``); action
            ``i * Nd + j`` is ``(speed_values[i], steering_values[j])``, as in the env.

    Keyword Args:
        gains: ``(k_y, k_psi, k_r)``. Defaults to ``(2, 1, 0)`` (the best of a small grid with
            speed 1 from :data:`VEHICLE_START`: V = -1.11, G = 0 without noise).
        target_speed: ``v_f`` [m/s]. Defaults to 1.
        steer_width: width of ``p_d`` [rad]. Defaults to 0.067 (one step of the default grid).
        speed_width: width of ``p_v`` [m/s]. Defaults to 0.5 (speed 2 gets 13 % of speed 1).
        epsilon: uniform mixing weight in ``(0, 1]``. Defaults to 0.2.

    Examples:
        >>> import safe_cce_envs as envs
        >>> env = envs.make("vehicle")
        >>> mu = SteeringControllerBehaviour.from_env(env)
        >>> p = mu(torch.tensor([[0.0, 0.2, 0.3, 0.5, 0.0, 0.0]]))
        >>> p.shape, bool(p.min() >= 0.2 / 130 - 1e-9), round(float(p.sum()), 5)
        (torch.Size([1, 130]), True, 1.0)
    """

    def __init__(self, speed_values, steering_values, *, gains: Sequence[float] = (2.0, 1.0, 0.0),
                 target_speed: float = 1.0, steer_width: float = 0.4 / 6, speed_width: float = 0.5,
                 epsilon: float = 0.2) -> None:
        if not 0 < epsilon <= 1:
            raise ValueError(f"epsilon must be in (0, 1] so that every action is covered; got {epsilon}.")
        if not (steer_width > 0 and speed_width > 0):
            raise ValueError("steer_width and speed_width must be > 0.")
        if len(gains) != 3:
            raise ValueError(f"gains must be (k_y, k_psi, k_r); got {gains!r}.")
        self.speed_values = torch.as_tensor(speed_values, dtype=torch.float32).reshape(-1)
        self.steering_values = torch.as_tensor(steering_values, dtype=torch.float32).reshape(-1)
        self.gains = tuple(float(g) for g in gains)
        self.target_speed, self.steer_width, self.speed_width = float(target_speed), float(steer_width), float(speed_width)
        self.epsilon = float(epsilon)
        self.num_actions = self.speed_values.numel() * self.steering_values.numel()
        p_v = torch.softmax(-((self.speed_values - self.target_speed) ** 2) / (2 * self.speed_width**2), -1)
        self._p_v = p_v

    @classmethod
    def from_env(cls, env, **kwargs) -> "SteeringControllerBehaviour":
        """The behaviour for an env's grids and target speed."""
        kwargs.setdefault("target_speed", env.target_speed)
        return cls(env.speed_values.cpu(), env.steering_values.cpu(), **kwargs)

    def steering(self, obs: torch.Tensor) -> torch.Tensor:
        """The controller's continuous steering command ``u(s)`` ``[...]`` [rad]."""
        k_y, k_psi, k_r = self.gains
        u = -k_y * obs[..., _Y] - k_psi * obs[..., _PSI] - k_r * obs[..., _R]
        return u.clamp(float(self.steering_values.min()), float(self.steering_values.max()))

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        obs = obs.float()
        u = self.steering(obs).unsqueeze(-1)
        steer = self.steering_values.to(obs.device)
        p_d = torch.softmax(-((steer - u) ** 2) / (2 * self.steer_width**2), -1)  # [..., Nd]
        joint = (self._p_v.to(obs.device).unsqueeze(-1) * p_d.unsqueeze(-2)).flatten(-2)  # [..., Ns * Nd]
        return (1 - self.epsilon) * joint + self.epsilon / self.num_actions

    def actor(self, *, in_key="observation", out_key="action") -> ProbabilisticActor:
        """mu as a TorchRL actor (``"logits"`` = log mu, a sampled ``"action"``)."""
        module = TensorDictModule(_BehaviourLogits(self), in_keys=[in_key], out_keys=["logits"])
        return ProbabilisticActor(module, in_keys=["logits"], out_keys=[out_key],
                                  distribution_class=torch.distributions.Categorical)

    def describe(self) -> dict:
        return {"kind": "steering-controller", "gains": list(self.gains), "target_speed": self.target_speed,
                "steer_width": self.steer_width, "speed_width": self.speed_width, "epsilon": self.epsilon,
                "speed_values": self.speed_values.tolist(), "steering_values": self.steering_values.tolist()}


class _BehaviourLogits(nn.Module):
    def __init__(self, behaviour: SteeringControllerBehaviour) -> None:
        super().__init__()
        self.behaviour = behaviour

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.behaviour(obs).log()



def noiseless(behaviour: SteeringControllerBehaviour) -> SteeringControllerBehaviour:
    """The same controller (gains, grids, target speed) without exploration: ``epsilon = 1e-6``
    and widths of 1e-3, so (almost) all mass is on the grid action nearest the command.

    Examples:
        >>> mu = SteeringControllerBehaviour([1.0, 2.0], [-0.2, 0.0, 0.2])
        >>> noiseless(mu)(torch.tensor([[0.0, 0.02, 0.0, 1.0, 0.0, 0.0]])).argmax(-1)  # -2 * 0.02 -> 0
        tensor([1])
    """
    return SteeringControllerBehaviour(behaviour.speed_values, behaviour.steering_values, gains=behaviour.gains,
                                       target_speed=behaviour.target_speed, steer_width=_NARROW,
                                       speed_width=_NARROW, epsilon=NOISELESS_EPSILON)
