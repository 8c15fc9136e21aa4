"""The vehicle's value features phi(s) and its policy network (for CCE, CAC and cloning).

- :func:`vehicle_value_features`: an RBF grid (or additive Chebyshev basis) over the scaled
  ``(y, psi, v_x)``, the coordinates the reward and the cost depend on.
- :func:`vehicle_policy`: a :class:`~safe_cce.modules.policies.FactorizedPolicyNet` (speed x steering
  softmax) inside a :class:`~safe_cce.modules.policies.NeuralPopulation`, on the scaled
  ``(y, psi, v_x, v_y, r)``.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch

from safe_cce.modules.features import ChebyshevFeatures, RadialBasisFeatures, SelectedFeatures, StateFeatures
from safe_cce.modules.policies import FactorizedPolicyNet, NeuralPopulation, PolicyPopulation

__all__ = ["VALUE_DIMS", "VALUE_LOW", "VALUE_HIGH", "POLICY_DIMS", "POLICY_LOW", "POLICY_HIGH",
           "vehicle_value_features", "vehicle_policy",
           "SteeringControllerPopulation"]

# indices into the observation (x, y, psi, v_x, v_y, r)
_Y, _PSI, _VX, _VY, _R = 1, 2, 3, 4, 5
VALUE_DIMS = (_Y, _PSI, _VX)
VALUE_LOW = (-0.5, -1.0, 0.0)
VALUE_HIGH = (0.5, 1.0, 3.0)
POLICY_DIMS = (_Y, _PSI, _VX, _VY, _R)
# the policy network's input box (x is not read); tighter than env.observation_bounds so that
# unit-scale weights already make the policy depend on the state where the car goes
POLICY_LOW = (-5.0, -0.5, -1.0, 0.0, -1.0, -3.0)
POLICY_HIGH = (50.0, 0.5, 1.0, 3.0, 1.0, 3.0)


def vehicle_value_features(kind: str = "rbf", *, centers: Sequence[int] = (5, 5, 3), order: int = 4,
                           dims: Sequence[int] = VALUE_DIMS, low: Sequence[float] = VALUE_LOW,
                           high: Sequence[float] = VALUE_HIGH) -> StateFeatures:
    """The linear value features phi(s) of the vehicle (for ETD inside CCE and CAC's critics).

    Args:
        kind: ``"rbf"`` (default): a Gaussian RBF grid with ``centers`` per coordinate over the
            scaled ``dims`` (default ``(y, psi, v_x)``, 5 x 5 x 3 = 75 centres + a constant);
            ``"chebyshev"``: Chebyshev polynomials up to ``order`` of each coordinate
            (``1 + order * len(dims)`` features, additive: no interactions).
        centers: RBF centres per coordinate.
        order: Chebyshev order.
        dims: observation coordinates used.
        low, high: scaling box of those coordinates (values outside are clamped).

    Returns:
        a :class:`SelectedFeatures` over the observation ``[..., 6]``.
    """
    if len(dims) != len(low) or len(dims) != len(high):
        raise ValueError("dims, low and high must have the same length.")
    if kind == "rbf":
        base = RadialBasisFeatures(list(centers), low=list(low), high=list(high))
    elif kind == "chebyshev":
        base = ChebyshevFeatures(order, low=list(low), high=list(high))
    else:
        raise ValueError(f"kind must be 'rbf' or 'chebyshev', got {kind!r}.")
    return SelectedFeatures(base, dims)


def vehicle_policy(env, *, hidden: int = 8, factorized: bool = True, temperature: float = 1.0,
                   seed: int = 0) -> NeuralPopulation:
    """The MLP softmax population of the vehicle.

    Observations are scaled to ``[-1, 1]`` (and clamped) on the box ``POLICY_LOW`` ..
    ``POLICY_HIGH``: ``|y| <= 0.5`` m, ``|psi| <= 1`` rad, ``0 <= v_x <= 3``, ``|v_y| <= 1``,
    ``|r| <= 3``, where the controlled car goes.

    Args:
        env: a :class:`~safe_cce_envs.vehicle.env.StraightPathNavigation` (grids and bounds).
        hidden, factorized: see :class:`FactorizedPolicyNet`.
        temperature: softmax temperature.
        seed: seeds the network's initial parameters (``population.initial_theta()``), drawn
            with a local generator.

    Returns:
        a :class:`~safe_cce.modules.policies.NeuralPopulation` over ``env.num_actions`` actions.
    """
    with torch.random.fork_rng():
        torch.manual_seed(int(seed))
        net = FactorizedPolicyNet(env.speed_values.numel(), env.steering_values.numel(), dims=POLICY_DIMS,
                                  hidden=hidden, factorized=factorized)
    return NeuralPopulation(net, env.num_actions, temperature=temperature, obs_scale=(POLICY_LOW, POLICY_HIGH))




class SteeringControllerPopulation(PolicyPopulation):
    """The behaviour's own controller family as a policy population, with free gains and noise.

    Member ``theta = (log k_y, log k_psi, k_r, log steer_width, log speed_width)`` steers toward
    ``u(s) = clamp(-k_y y - k_psi psi - k_r r, d_min, d_max)``; its joint logit of action
    ``i * Nd + j`` is ``-(d_j - u)^2 / (2 steer_width^2) - (v_i - v_f)^2 / (2 speed_width^2)``:
    the :class:`~safe_cce.vehicle.steering_behaviour.SteeringControllerBehaviour` without its uniform
    mixing, so :meth:`behaviour_theta` of the behaviour's gains and widths is its clone. Five
    parameters instead of the network's 255: CEM searches gains and noise directly, and no
    member is a policy unlike any controller, whose off-policy estimate would be meaningless.

    Args:
        speed_values, steering_values: the env's grids.
        target_speed: ``v_f``.

    Examples:
        >>> pop = SteeringControllerPopulation([1.0, 2.0], [-0.2, 0.0, 0.2])
        >>> theta = pop.behaviour_theta(gains=(2.0, 1.0, 0.0), steer_width=0.01, speed_width=0.01)
        >>> pop.log_probs(theta, torch.tensor([[0.0, 0.02, 0.0, 1.0, 0.0, 0.0]])).exp().argmax(-1)
        tensor([[1]])
    """

    param_dim = 5

    def __init__(self, speed_values, steering_values, *, target_speed: float = 1.0) -> None:
        speeds = torch.as_tensor(speed_values, dtype=torch.float32).reshape(-1)
        steers = torch.as_tensor(steering_values, dtype=torch.float32).reshape(-1)
        super().__init__(speeds.numel() * steers.numel())
        self.register_buffer("speed_values", speeds)
        self.register_buffer("steering_values", steers)
        self.target_speed = float(target_speed)

    @classmethod
    def from_env(cls, env) -> "SteeringControllerPopulation":
        return cls(env.speed_values.cpu(), env.steering_values.cpu(), target_speed=env.target_speed)

    @staticmethod
    def behaviour_theta(*, gains, steer_width: float, speed_width: float) -> torch.Tensor:
        """``theta [5]`` of the controller with these gains (``k_y, k_psi > 0``) and widths."""
        k_y, k_psi, k_r = (float(g) for g in gains)
        if not (k_y > 0 and k_psi > 0 and steer_width > 0 and speed_width > 0):
            raise ValueError(f"k_y, k_psi and the widths must be > 0 (they are searched in log space); got "
                             f"gains {tuple(gains)}, widths {steer_width}, {speed_width}.")
        return torch.tensor([math.log(k_y), math.log(k_psi), k_r, math.log(steer_width), math.log(speed_width)])

    def logits_from(self, theta: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
        batch = inputs.shape[:-1]
        k_y, k_psi, k_r, steer_w, speed_w = theta.to(inputs.dtype).reshape(theta.shape[0], *([1] * len(batch)), 5).unbind(-1)
        steers = self.steering_values.to(inputs)
        u = -(k_y.exp() * inputs[..., _Y] + k_psi.exp() * inputs[..., _PSI] + k_r * inputs[..., _R])
        u = u.clamp(float(steers.min()), float(steers.max()))  # [N, *batch]
        steer = -((steers - u.unsqueeze(-1)) ** 2) / (2 * steer_w.exp().unsqueeze(-1) ** 2)  # [N, *batch, Nd]
        speed = -((self.speed_values.to(inputs) - self.target_speed) ** 2) / (2 * speed_w.exp().unsqueeze(-1) ** 2)
        return (speed.unsqueeze(-1) + steer.unsqueeze(-2)).flatten(-2)
