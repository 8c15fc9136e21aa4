"""Off-Pol-CCE and CAC on the straight-path vehicle (the paper's Fig. 9), end to end.

Pieces (each usable alone):

- :class:`SteeringControllerBehaviour`: the behaviour policy mu, a feedback steering controller
  toward ``y = 0`` at the target speed, softened over the neighbouring grid actions and mixed
  with the uniform policy, so every action has probability ``>= epsilon / A``.
- :func:`vehicle_value_features`: the linear features phi(s) of prediction (ETD critics of CCE
  and CAC), radial basis functions over the scaled ``(y, psi, v_x)`` by default.
- :func:`vehicle_policy`: a small MLP softmax policy population (:class:`FactorizedPolicyNet`
  inside a :class:`~safe_cce.policies.NeuralPopulation`).
- :func:`run_vehicle_cce` / :func:`run_vehicle_cac`: checkpointed (resumable) training runs;
  :func:`monte_carlo` the Fig. 9 evaluation (discounted V and G curves over sample paths).

Design (the paper gives the benchmark, not these settings):

- ``beta`` is concentrated on one start state (the paper's Fig. 9), :data:`VEHICLE_START`
  ``(x, y, psi, v_x, v_y, r) = (0, 0.2, 0.3, 0.5, 0, 0)``: 20 cm off the line, heading 0.3 rad
  away from it, at half the target speed. Training episodes (behaviour data and CAC) restart
  there every ``train_horizon`` steps (default 100: with ``gamma = 0.9``, ``gamma^100 ~ 3e-5``,
  so the start region is revisited often instead of the car spending 400 steps on the line).
- Value features: the reward ``-|y| - lambda_1 (v - v_f)^2`` and the cost
  ``max(0, d (sgn y + sgn psi))`` depend on ``y``, ``psi`` and the speed; a joint RBF grid over
  these three (5 x 5 x 3 = 75 centres + bias, on a box that covers where the controlled car
  goes: ``|y| <= 0.5``, ``|psi| <= 1``, ``0 <= v_x <= 3``; the map clamps outside) captures the
  sign interaction of the cost with far fewer features than a grid over all six dimensions
  (3^6 = 729). ``x`` is irrelevant (the road is straight) and ``v_y``, ``r`` are small for a
  controlled car. ``"chebyshev"`` (additive, per coordinate, no interactions) is the alternative.
- Policy: :class:`FactorizedPolicyNet`, a one-hidden-layer tanh MLP on the scaled
  ``(y, psi, v_x, v_y, r)`` whose joint logit of action ``(speed i, steering j)`` is
  ``speed_logit_i + steer_logit_j``, i.e. a softmax over the ``A = 130`` grid actions that is a
  product of a speed and a steering distribution. It has 8 x 5 + 8 + 9 x 23 = 255 parameters
  against 1 218 for an unfactorised head, which matters for CEM and SPSA alike.
  ``factorized=False`` gives the plain ``A``-way head.
- Where the search starts (``VehicleConfig.init``): ETD estimates of policies far from the
  behaviour are biased, not just noisy (the uniform policy: ETD V = -3.5, G = 0; Monte Carlo
  V = -12.7, G = 1.57), so by default both methods start from the behaviour policy cloned into
  the network by cross-entropy on the dataset (``"clone"``), and CEM keeps its samples in a
  trust region (:class:`ReliableEvaluator`: importance-weight ESS >= 0.4, estimates within
  the attainable range). ``init="zeros"`` (the uniform policy, the paper's start) and
  ``"network"`` (the network's random init) are options.
- Budget: the paper runs 1e6 learning iterations; the defaults (12 CE iterations of 48
  samples on 10 240 transitions; CAC with as many env samples) finish in about two minutes
  on two CPU cores.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor

import envs
from safe_cce.cac import ConstrainedActorCritic, PowerSchedule
from safe_cce.cem import ConstrainedCEM, GaussianSearchDistribution
from safe_cce.checkpoint import load_checkpoint
from safe_cce.runloop import run_checkpointed, write_rows_csv
from safe_cce.data import BehaviourDataset, collect
from safe_cce.features import ChebyshevFeatures, RadialBasisFeatures, StateFeatures
from safe_cce.policies import NeuralPopulation
from safe_cce.prediction.evaluators import OffPolicyEvaluator

__all__ = [
    "VEHICLE_START",
    "SteeringControllerBehaviour",
    "SelectedFeatures",
    "vehicle_value_features",
    "FactorizedPolicyNet",
    "vehicle_policy",
    "VehicleConfig",
    "make_vehicle_env",
    "vehicle_dataset",
    "build_vehicle_cce",
    "run_vehicle_cce",
    "build_vehicle_cac",
    "run_vehicle_cac",
    "monte_carlo",
    "write_rows_csv",
    "ReliableEvaluator",
    "clone_behaviour",
    "make_behaviour",
    "make_value_features",
    "start_features",
    "initial_theta",
]

VEHICLE_START = (0.0, 0.2, 0.3, 0.5, 0.0, 0.0)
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


# --------------------------------------------------------------------------- behaviour policy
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


# --------------------------------------------------------------------------- features
class SelectedFeatures(StateFeatures):
    """A feature map applied to some coordinates of the observation: ``phi(s) = base(s[dims])``.

    Args:
        base: a feature map over ``len(dims)`` coordinates.
        dims: the observation coordinates it reads.

    Examples:
        >>> f = SelectedFeatures(ChebyshevFeatures(2, low=[-1.0], high=[1.0]), dims=[1])
        >>> f(torch.tensor([[5.0, 0.5]]))
        tensor([[ 1.0000,  0.5000, -0.5000]])
    """

    def __init__(self, base: StateFeatures, dims: Sequence[int], **keys) -> None:
        super().__init__(**keys)
        self.base = base
        self.register_buffer("dims", torch.as_tensor(list(dims), dtype=torch.long))
        self.dim = base.dim

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        return self.base.features(obs.index_select(-1, self.dims.to(obs.device)))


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


# --------------------------------------------------------------------------- policy
class FactorizedPolicyNet(nn.Module):
    """Logits over a speed x steering grid from a one-hidden-layer tanh MLP.

    ``h = tanh(W_1 x + b_1)`` on the inputs ``x = obs[..., dims]``; the head gives ``Ns`` speed
    and ``Nd`` steering logits and the joint logit of action ``i * Nd + j`` is
    ``speed_i + steer_j`` (``factorized=True``), or the head gives all ``Ns * Nd`` logits directly
    (``factorized=False``).

    Args:
        num_speeds, num_steers: grid sizes.
        hidden: hidden units.
        dims: observation coordinates read (after the population's scaling).
        factorized: product head (default) or a plain joint head.
    """

    def __init__(self, num_speeds: int, num_steers: int, *, hidden: int = 8,
                 dims: Sequence[int] = POLICY_DIMS, factorized: bool = True) -> None:
        super().__init__()
        if hidden < 1:
            raise ValueError(f"hidden must be >= 1, got {hidden}.")
        self.num_speeds, self.num_steers, self.factorized = int(num_speeds), int(num_steers), bool(factorized)
        # a plain list, not a buffer: NeuralPopulation flattens every parameter *and buffer*
        self.dims = [int(d) for d in dims]
        self.hidden = nn.Linear(len(dims), hidden)
        out = num_speeds + num_steers if factorized else num_speeds * num_steers
        self.head = nn.Linear(hidden, out)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        h = torch.tanh(self.hidden(obs[..., self.dims]))
        z = self.head(h)
        if not self.factorized:
            return z
        speed, steer = z[..., : self.num_speeds], z[..., self.num_speeds :]
        return (speed.unsqueeze(-1) + steer.unsqueeze(-2)).flatten(-2)


def vehicle_policy(env, *, hidden: int = 8, factorized: bool = True, temperature: float = 1.0,
                   seed: int = 0) -> NeuralPopulation:
    """The MLP softmax population of the vehicle.

    Observations are scaled to ``[-1, 1]`` (and clamped) on the box ``POLICY_LOW`` ..
    ``POLICY_HIGH``: ``|y| <= 0.5`` m, ``|psi| <= 1`` rad, ``0 <= v_x <= 3``, ``|v_y| <= 1``,
    ``|r| <= 3``, where the controlled car goes.

    Args:
        env: a :class:`~envs.vehicle.StraightPathNavigation` (grids and bounds).
        hidden, factorized: see :class:`FactorizedPolicyNet`.
        temperature: softmax temperature.
        seed: seeds the network's initial parameters (``population.initial_theta()``), drawn
            with a local generator.

    Returns:
        a :class:`~safe_cce.policies.NeuralPopulation` over ``env.num_actions`` actions.
    """
    with torch.random.fork_rng():
        torch.manual_seed(int(seed))
        net = FactorizedPolicyNet(env.speed_values.numel(), env.steering_values.numel(), hidden=hidden,
                                  factorized=factorized)
    return NeuralPopulation(net, env.num_actions, temperature=temperature, obs_scale=(POLICY_LOW, POLICY_HIGH))


def clone_behaviour(population: NeuralPopulation, dataset: BehaviourDataset, *, steps: int = 300,
                    lr: float = 0.05, seed: int = 0) -> torch.Tensor:
    """Fit the population to the dataset's behaviour probabilities (cross-entropy, full batch Adam).

    Minimises ``-sum_a mu(a|s_t) log pi_theta(a|s_t)`` averaged over the dataset, from the
    network's initial parameters (``seed`` seeds them). Returns the flat ``theta [d]``.
    """
    td = dataset.transitions()
    if "behaviour_probs" not in td.keys():
        raise ValueError("cloning needs the full behaviour rows ('behaviour_probs') in the dataset.")
    inputs = population.preprocess(td.get("observation"))
    target = td.get("behaviour_probs").float()
    with torch.random.fork_rng():
        torch.manual_seed(int(seed))
        for m in population.network.modules():
            if isinstance(m, nn.Linear):
                m.reset_parameters()
        theta = population.initial_theta().clone().requires_grad_(True)
    opt = torch.optim.Adam([theta], lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        logp = population.log_probs_from(theta[None], inputs)[0]
        loss = -(target * logp).sum(-1).mean()
        loss.backward()
        opt.step()
    return theta.detach()


# --------------------------------------------------------------------------- reliable evaluation
class ReliableEvaluator:
    """Batched OPE in chunks of samples, with unreliable estimates replaced by pessimistic bounds.

    Off-policy estimates of policies far from the behaviour are not just noisy but biased
    (the data do not visit the states those policies reach): on the vehicle, ETD puts the
    uniform policy at V = -3.5 and G = 0 where Monte Carlo gives -12.7 and 1.57, and a random
    network at V = +1.2 although every reward is <= 0. CEM would chase such errors, so a
    sample is *rejected* when

    - its importance-weight effective sample size (``"ess"``, a fraction of T) is below
      ``min_ess`` (a trust region around the behaviour policy), or
    - an estimate lies outside the range that any policy can attain: ``V > value_max + tol``
      or ``G_k < constraint_min - tol`` (on the vehicle every reward is <= 0 and every cost
      >= 0, so ``value_max = 0`` and ``constraint_min = 0``; ``tol`` absorbs the estimation
      noise of policies that really sit at the bound). Such estimates mean the emphatic LSTD
      system is ill-conditioned for that policy, which happens as CEM pushes the ESS down.

    A rejected sample gets the constraint ``constraint_ceiling`` (it is infeasible) and the
    objective ``value_floor * (1 + max(0, min_ess - ess) / min_ess)`` (``value_floor < 0``): it
    ranks below every accepted sample, and among rejected samples those nearer the trust
    region rank first, so a generation that is rejected entirely still moves back toward it. The raw estimates stay in ``"raw_value"`` / ``"raw_constraint"`` (and
    ``"raw_constraint_<k>"`` ``[N]``), the flag in ``"rejected"``.

    Args:
        evaluator: an :class:`~safe_cce.prediction.evaluators.OffPolicyEvaluator`.
        min_ess: ESS fraction below which an estimate is rejected (0 disables).
        value_max, constraint_min: the attainable bounds (None disables each check).
        tol: slack of the bound checks.
        value_floor: objective given to rejected samples.
        constraint_ceiling: ``[K]`` constraint given to rejected samples.
        chunk: samples per evaluator call (bounds the ``[N, T, A]`` ratio tensor).
    """

    def __init__(self, evaluator: OffPolicyEvaluator, *, min_ess: float = 0.4, value_max: float | None = 0.0,
                 constraint_min: float | None = 0.0, tol: float = 0.05, value_floor: float = -100.0,
                 constraint_ceiling: float | Sequence[float] = 8.0, chunk: int = 16) -> None:
        if not value_floor < 0:
            raise ValueError(f"value_floor must be < 0, got {value_floor}.")
        self.evaluator, self.min_ess, self.chunk = evaluator, float(min_ess), int(chunk)
        self.value_max, self.constraint_min, self.tol = value_max, constraint_min, float(tol)
        self.value_floor = float(value_floor)
        self.constraint_ceiling = torch.as_tensor(constraint_ceiling, dtype=torch.float64).reshape(-1)

    def __call__(self, theta: torch.Tensor) -> TensorDict:
        outs = [self.evaluator(t).exclude("weights") for t in theta.split(self.chunk)]
        out = torch.cat(outs)
        value, constraint = out.get("value"), out.get("constraint")
        bad = out.get("ess") < self.min_ess
        if self.value_max is not None:
            bad |= value > self.value_max + self.tol
        if self.constraint_min is not None:
            bad |= (constraint < self.constraint_min - self.tol).any(-1)
        bad |= ~(torch.isfinite(value) & torch.isfinite(constraint).all(-1))
        out.set("raw_value", value.clone())
        out.set("raw_constraint", constraint.clone())
        for k in range(constraint.shape[1]):  # [N] entries, so that the trainer logs their means
            out.set(f"raw_constraint_{k}", constraint[:, k].clone())
        ess = out.get("ess").to(value)
        shortfall = ((self.min_ess - ess).clamp_min(0.0) / self.min_ess) if self.min_ess > 0 else torch.zeros_like(ess)
        out.set("value", torch.where(bad, self.value_floor * (1.0 + shortfall), value))
        ceiling = self.constraint_ceiling.to(constraint).expand_as(constraint)
        out.set("constraint", torch.where(bad[:, None], ceiling, constraint))
        out.set("rejected", bad.to(value.dtype))
        return out


# --------------------------------------------------------------------------- configuration
@dataclass
class VehicleConfig:
    """Settings of the vehicle experiment (all JSON-serialisable).

    Problem and data:
        seed: seeds data collection, cloning, CEM, CAC and the Monte Carlo evaluation.
        env_kwargs: extra :class:`~envs.vehicle.StraightPathNavigation` arguments (``friction``,
            ``params``, grids, ``thresholds``, ``gamma``, ...).
        start: the start state of ``beta`` (:data:`VEHICLE_START`).
        train_horizon: steps before a training episode (behaviour data, CAC) restarts.
        data_envs, data_steps: the behaviour dataset has ``data_envs * data_steps`` transitions.
        epsilon, gains, steer_width, speed_width: the behaviour policy
            (:class:`SteeringControllerBehaviour`).

    Representations:
        features, centers, order: value features (:func:`vehicle_value_features`).
        hidden, factorized, temperature: the policy (:func:`vehicle_policy`).
        init: ``"clone"`` (the behaviour fitted by cross-entropy, default), ``"zeros"`` (the
            uniform policy, the paper's start) or ``"network"`` (the network's random init);
            CCE's initial mean and CAC's initial theta. clone_steps: Adam steps of the fit.

    Off-Pol-CCE:
        iterations, samples, elite_fraction: M, n_j, rho.
        init_std, min_std, smoothing, std_smoothing, covariance: the search distribution.
        weighting, infeasible_rank, strict: elite selection and weights.
        margin: CEM selects against ``alpha - margin``.
        evaluator, lam, ridge: the OPE method (closed-form ETD by default), lambda, ridge.
        min_ess, value_floor, constraint_ceiling: the trust region of :class:`ReliableEvaluator`.
        chunk: samples per evaluator call.

    CAC (:class:`~safe_cce.cac.ConstrainedActorCritic`):
        cac_steps: env steps per simulation; CAC uses ``2 * cac_replicas * cac_steps`` samples
            (default: as many as CCE's dataset).
        cac_replicas: independent replicas R (replica 0 is the reported policy).
        cac_steps_per_iteration: env steps per logged / checkpointed iteration.
        cac_critic_step, cac_actor_step, cac_multiplier_step: scales of the power-law step
            sizes ``a(n) = s (1e4 / (1e4 + n))^0.55``, ``b: ^0.7``, ``c: ^0.9``.
        cac_perturbation, cac_actor_every, cac_theta_max, cac_lambda_max: SPSA size, actor
            period, parameter box and multiplier cap. The defaults were picked on this problem
            from a few short runs: the library's tabular defaults (actor 15, perturbation 1.5)
            make a 255-parameter network diverge within 500 steps.

    Evaluation:
        mc_runs: Monte Carlo sample paths (the paper: 10). eval_steps: their length (400).
    """

    seed: int = 0
    env_kwargs: dict = field(default_factory=dict)
    start: list = field(default_factory=lambda: list(VEHICLE_START))
    train_horizon: int = 100
    data_envs: int = 64
    data_steps: int = 160
    epsilon: float = 0.2
    gains: list = field(default_factory=lambda: [2.0, 1.0, 0.0])
    steer_width: float = 0.4 / 6
    speed_width: float = 0.5
    features: str = "rbf"
    centers: list = field(default_factory=lambda: [5, 5, 3])
    order: int = 4
    hidden: int = 8
    factorized: bool = True
    temperature: float = 1.0
    init: str = "clone"
    clone_steps: int = 200
    iterations: int = 12
    samples: int = 48
    elite_fraction: float = 0.1
    init_std: float = 0.3
    min_std: float = 0.02
    smoothing: float = 0.7
    std_smoothing: float = 0.5
    covariance: str = "diagonal"
    weighting: str = "uniform"
    infeasible_rank: str = "objective"
    strict: bool = True
    margin: float = 0.0
    evaluator: str = "etd-lstd"
    lam: float = 0.1
    ridge: float = 1e-6
    min_ess: float = 0.4
    value_floor: float = -100.0
    constraint_ceiling: float = 8.0
    chunk: int = 16
    cac_steps: int = 5120
    cac_replicas: int = 1
    cac_steps_per_iteration: int = 256
    cac_critic_step: float = 0.2
    cac_actor_step: float = 1e-3
    cac_multiplier_step: float = 0.02
    cac_perturbation: float = 0.2
    cac_actor_every: int = 100
    cac_theta_max: float = 20.0
    cac_lambda_max: float = 100.0
    mc_runs: int = 10
    eval_steps: int = 400

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def make_vehicle_env(config: VehicleConfig, batch_size: int, *, horizon: int | None = None, seed: int | None = None):
    """The benchmark env with ``beta`` on ``config.start`` and ``batch_size`` cars."""
    kwargs = {**config.env_kwargs, "initial_state": list(config.start), "batch_size": [int(batch_size)]}
    kwargs["horizon"] = int(horizon if horizon is not None else config.train_horizon)
    return envs.make("vehicle", seed=config.seed if seed is None else seed, **kwargs)


def make_behaviour(config: VehicleConfig, env) -> SteeringControllerBehaviour:
    return SteeringControllerBehaviour.from_env(env, gains=config.gains, steer_width=config.steer_width,
                                                speed_width=config.speed_width, epsilon=config.epsilon)


def make_value_features(config: VehicleConfig) -> StateFeatures:
    return vehicle_value_features(config.features, centers=config.centers, order=config.order)


def start_features(features: StateFeatures, config: VehicleConfig) -> torch.Tensor:
    """``E_beta[phi] = phi(start)`` ``[m]`` (beta is a point mass)."""
    return features.features(torch.tensor(config.start, dtype=torch.float32)[None])[0]


def vehicle_dataset(config: VehicleConfig, path: str | Path | None = None, *, progress: bool = False) -> BehaviourDataset:
    """The behaviour dataset: loaded from ``path`` if one is saved there, else collected (and saved)."""
    if path is not None and (Path(path) / "safe_cce_dataset.json").is_file():
        ds = BehaviourDataset.load(path)
        want = {"data_envs": config.data_envs, "data_steps": config.data_steps, "seed": config.seed}
        got = {"data_envs": ds.metadata.get("num_envs"), "data_steps": ds.metadata.get("num_steps"),
               "seed": ds.metadata.get("seed")}
        if got != want:
            raise ValueError(f"the dataset in {path} was collected with {got}, the config asks for {want}.")
        behaviour = make_behaviour(config, make_vehicle_env(config, 1)).describe()
        for key, value in (("behaviour", behaviour), ("start", list(config.start)),
                           ("train_horizon", config.train_horizon)):
            if json.loads(json.dumps(ds.metadata.get(key))) != json.loads(json.dumps(value)):
                raise ValueError(f"the dataset in {path} has {key} = {ds.metadata.get(key)!r}; the config asks for {value!r}.")
        return ds
    env = make_vehicle_env(config, config.data_envs)
    ds = collect(env, make_behaviour(config, env), config.data_steps, seed=config.seed, progress=progress,
                 metadata={"start": list(config.start), "train_horizon": config.train_horizon})
    if path is not None:
        ds.save(path)
    return ds


def initial_theta(config: VehicleConfig, population: NeuralPopulation, dataset: BehaviourDataset | None) -> torch.Tensor:
    """The starting parameters ``[d]`` of both methods (see ``VehicleConfig.init``)."""
    if config.init == "zeros":
        return torch.zeros(population.param_dim)
    if config.init == "network":
        return population.initial_theta().clone()
    if config.init == "clone":
        if dataset is None:
            raise ValueError("init='clone' needs the behaviour dataset.")
        return clone_behaviour(population, dataset, steps=config.clone_steps, seed=config.seed)
    raise ValueError(f"init must be 'clone', 'zeros' or 'network', got {config.init!r}.")


# settings that only the evaluation or only the other method reads: a resumed run may change them
_EVAL_FIELDS = ("mc_runs", "eval_steps")
_CCE_FIELDS = ("iterations", "samples", "elite_fraction", "init_std", "min_std", "smoothing", "std_smoothing",
               "covariance", "weighting", "infeasible_rank", "strict", "margin", "evaluator", "lam", "ridge",
               "min_ess", "value_floor", "constraint_ceiling", "chunk")


def _relevant(config: dict, method: str) -> dict:
    if method == "cce":
        return {k: v for k, v in config.items() if not k.startswith("cac_") and k not in _EVAL_FIELDS}
    return {k: v for k, v in config.items() if k not in _CCE_FIELDS and k not in _EVAL_FIELDS}


def _open_checkpoint(out: Path, config: VehicleConfig, resume: bool, grow: str):
    """The saved state of a run in ``out`` (or None), checking that its config matches.

    Only the settings the method reads are compared, and ``grow`` (its length) may change.
    """
    method = "cce" if grow == "iterations" else "cac"
    ckpt = out / "checkpoint.pt"
    if ckpt.is_file() and not resume:
        raise FileExistsError(f"{out} already holds a run; pass resume=True (--resume) or choose another --out.")
    if not (resume and ckpt.is_file()):
        return None
    state = load_checkpoint(ckpt)
    saved = _relevant(dict(state["config"], **{grow: getattr(config, grow)}), method)
    now = _relevant(config.to_dict(), method)
    if saved != now:
        diff = {k: (saved.get(k), v) for k, v in now.items() if saved.get(k) != v}
        raise ValueError(f"resume with a different configuration than the checkpoint in {out}: {diff}")
    return state


# --------------------------------------------------------------------------- Off-Pol-CCE
def build_vehicle_cce(config: VehicleConfig, dataset: BehaviourDataset, theta0: torch.Tensor | None = None):
    """Population, features, (reliable) evaluator and constrained-CEM trainer for ``config``.

    Returns:
        dict with ``population``, ``features``, ``evaluator`` (:class:`ReliableEvaluator`),
        ``trainer`` (:class:`~safe_cce.cem.ConstrainedCEM`) and ``thresholds``.
    """
    probe = make_vehicle_env(config, 1)
    population = vehicle_policy(probe, hidden=config.hidden, factorized=config.factorized,
                                temperature=config.temperature, seed=config.seed)
    features = make_value_features(config)
    ope = OffPolicyEvaluator(dataset, population, features, gamma=probe.gamma,
                             initial_features=start_features(features, config), method=config.evaluator,
                             lam=config.lam, ridge=config.ridge)
    K = probe.num_constraints
    evaluator = ReliableEvaluator(ope, min_ess=config.min_ess, value_floor=config.value_floor,
                                  constraint_ceiling=[config.constraint_ceiling] * K, chunk=config.chunk)
    mean = torch.zeros(population.param_dim) if theta0 is None else theta0.float()
    distribution = GaussianSearchDistribution(
        mean, std=config.init_std, covariance=config.covariance, smoothing=config.smoothing,
        std_smoothing=config.std_smoothing, min_std=config.min_std)
    trainer = ConstrainedCEM(
        evaluator, distribution, probe.thresholds - config.margin, num_samples=config.samples,
        elite_fraction=config.elite_fraction, maximize=True, infeasible_rank=config.infeasible_rank,
        weighting=config.weighting, strict=config.strict, seed=config.seed)
    return {"population": population, "features": features, "evaluator": evaluator, "trainer": trainer,
            "thresholds": probe.thresholds.tolist()}


def _cce_row(metrics, K: int, samples: int) -> dict:
    row = {"iteration": int(metrics["iteration"]) + 1, "samples_used": samples,
           "estimated_value": float(metrics["mean_raw_value"])}
    for k in range(K):
        row[f"estimated_constraint_{k}"] = float(metrics[f"mean_raw_constraint_{k}"])
    row["mean_ess"] = float(metrics["mean_ess"])
    row["mean_rejected"] = float(metrics["mean_rejected"])
    for key in ("num_feasible", "elite_value_mean", "value_q50", "value_q90", "std_mean", "ess_mean", "rejected_mean"):
        if key in metrics.keys():
            row[key] = float(metrics[key])
    return row


def run_vehicle_cce(
    config: VehicleConfig,
    out: str | Path,
    *,
    dataset: BehaviourDataset | None = None,
    theta0: torch.Tensor | None = None,
    resume: bool = False,
    progress: bool = False,
    on_iteration: Callable[[dict], None] | None = None,
) -> dict[str, Any]:
    """Run (or resume) Off-Pol-CCE on the vehicle from one behaviour dataset, checkpointed.

    Writes into ``out``: ``checkpoint.pt`` (after every iteration; ``resume=True`` continues
    from it exactly as the uninterrupted run would), ``metrics.csv`` (per iteration: the
    ETD estimates of the mean policy's V and G, ESS, ...), ``final_policy.pt``
    (``{"theta", "config"}``) and ``dataset/`` when no dataset is passed.

    Args:
        config: the settings (``iterations`` may grow on resume; nothing else may change).
        out: output folder.
        dataset: the behaviour data (default: loaded from / collected into ``out/dataset``).
        theta0: the initial mean (default: :func:`initial_theta`); ignored on resume.
        resume, progress, on_iteration: as in :func:`safe_cce.experiment.run_finite_cce`.

    Returns:
        dict with ``"theta"`` (the final mean ``[d]``), ``"history"`` (the metrics rows),
        ``"population"``, ``"samples_used"`` (dataset transitions), ``"wall_seconds"``,
        ``"iterations"`` and ``"best_feasible"`` (the trainer's record, or None).
    """

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state = _open_checkpoint(out, config, resume, "iterations")
    start = time.perf_counter()
    if dataset is None:
        dataset = vehicle_dataset(config, out / "dataset", progress=progress)
    probe = make_vehicle_env(config, 1)
    population = vehicle_policy(probe, hidden=config.hidden, factorized=config.factorized,
                                temperature=config.temperature, seed=config.seed)
    if state is None and theta0 is None:
        theta0 = initial_theta(config, population, dataset)
    parts = build_vehicle_cce(config, dataset, theta0)
    trainer, population = parts["trainer"], parts["population"]
    K = len(parts["thresholds"])
    rows: list[dict] = []
    elapsed = time.perf_counter() - start
    if state is not None:
        trainer.load_state_dict(state["trainer"])
        rows, elapsed = state["rows"], state["elapsed"]
    samples = len(dataset)
    elapsed = run_checkpointed(
        trainer, config.iterations, out / "checkpoint.pt", config=config.to_dict(),
        make_row=lambda m: _cce_row(m, K, samples), rows=rows, elapsed=elapsed, metrics_csv=out / "metrics.csv",
        progress=progress, desc="Off-Pol-CCE", postfix=("estimated_value", "estimated_constraint_0"),
        on_iteration=on_iteration,
    )
    theta = trainer.mean.clone()
    torch.save({"theta": theta, "config": config.to_dict()}, out / "final_policy.pt")
    best = trainer.best_feasible
    best = None if best is None else {k: v.clone() for k, v in best.items()}
    return {"theta": theta, "history": rows, "population": population, "samples_used": samples,
            "wall_seconds": elapsed, "iterations": trainer.iteration, "best_feasible": best}


# --------------------------------------------------------------------------- CAC
def build_vehicle_cac(config: VehicleConfig, theta0: torch.Tensor | None = None):
    """Env ``[2R]``, population, features and :class:`~safe_cce.cac.ConstrainedActorCritic` for ``config``."""
    R = config.cac_replicas
    if R < 1:
        raise ValueError(f"cac_replicas must be >= 1, got {R}.")
    env = make_vehicle_env(config, 2 * R)
    population = vehicle_policy(env, hidden=config.hidden, factorized=config.factorized,
                                temperature=config.temperature, seed=config.seed)
    features = make_value_features(config)
    cac = ConstrainedActorCritic(
        env, population, features, initial_features=start_features(features, config),
        critic_step=PowerSchedule(config.cac_critic_step, 0.55, 1e4),
        actor_step=PowerSchedule(config.cac_actor_step, 0.7, 1e4),
        multiplier_step=PowerSchedule(config.cac_multiplier_step, 0.9, 1e4),
        perturbation=config.cac_perturbation, actor_every=config.cac_actor_every,
        steps_per_iteration=config.cac_steps_per_iteration, theta_max=config.cac_theta_max,
        lambda_max=config.cac_lambda_max, initial_theta=None if theta0 is None else theta0.float(),
        seed=config.seed)
    return {"env": env, "population": population, "features": features, "trainer": cac}


def run_vehicle_cac(
    config: VehicleConfig,
    out: str | Path,
    *,
    theta0: torch.Tensor | None = None,
    dataset: BehaviourDataset | None = None,
    resume: bool = False,
    progress: bool = False,
    on_iteration: Callable[[dict], None] | None = None,
) -> dict[str, Any]:
    """Run (or resume) the constrained actor-critic baseline on the vehicle, checkpointed.

    CAC learns online: it drives ``2 * cac_replicas`` cars (nominal and SPSA-perturbed
    simulation per replica) from ``config.start`` for ``cac_steps`` steps, restarting every
    ``train_horizon`` steps. One iteration is ``cac_steps_per_iteration`` steps; the checkpoint
    (parameters, multipliers, critics, the cars' states and every generator) is written after
    each, and ``resume=True`` continues exactly. Writes ``checkpoint.pt``, ``metrics.csv``
    (critic estimates of V and G at the start, multiplier, samples) and ``final_policy.pt``.

    Args:
        config: the settings (``cac_steps`` may grow on resume).
        out: output folder.
        theta0: initial parameters (default: :func:`initial_theta`, which for ``init="clone"``
            needs ``dataset`` or a dataset saved in ``out/dataset``); ignored on resume.
        dataset: behaviour data, only used to clone the initial policy.

    Returns:
        dict with ``"theta"`` (replica 0's final parameters ``[d]``), ``"thetas"`` ``[R, d]``,
        ``"history"``, ``"population"``, ``"samples_used"`` (env samples over both simulations
        and all replicas), ``"wall_seconds"`` and ``"iterations"``.
    """

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if config.cac_steps % config.cac_steps_per_iteration:
        raise ValueError("cac_steps must be a multiple of cac_steps_per_iteration.")
    state = _open_checkpoint(out, config, resume, "cac_steps")
    start = time.perf_counter()
    if state is None and theta0 is None:
        if config.init == "clone" and dataset is None:
            dataset = vehicle_dataset(config, out / "dataset", progress=progress)
        probe = make_vehicle_env(config, 1)
        population = vehicle_policy(probe, hidden=config.hidden, factorized=config.factorized,
                                    temperature=config.temperature, seed=config.seed)
        theta0 = initial_theta(config, population, dataset)
    parts = build_vehicle_cac(config, theta0)
    cac, population = parts["trainer"], parts["population"]
    rows: list[dict] = []
    elapsed = time.perf_counter() - start
    if state is not None:
        cac.load_state_dict(state["trainer"])
        rows, elapsed = state["rows"], state["elapsed"]
    total = config.cac_steps // config.cac_steps_per_iteration
    K = cac.num_constraints
    def make_row(m) -> dict:
        row = {"iteration": int(m["iteration"]) + 1, "samples_used": int(m["env_steps"]),
               "estimated_value": float(m["value_estimate"])}
        for k in range(K):
            row[f"estimated_constraint_{k}"] = float(m["constraint_estimate"][k])
        for k in range(K):
            row[f"multiplier_{k}"] = float(m["multiplier"][k])
        row.update(lagrangian=float(m["lagrangian"]), theta_norm=float(m["theta_norm"]),
                   actor_updates=int(m["actor_updates"]))
        return row

    elapsed = run_checkpointed(
        cac, total, out / "checkpoint.pt", config=config.to_dict(), make_row=make_row, rows=rows,
        elapsed=elapsed, metrics_csv=out / "metrics.csv", progress=progress, desc="CAC",
        postfix=("estimated_value", "estimated_constraint_0"), on_iteration=on_iteration,
    )
    thetas = cac.theta.clone()
    torch.save({"theta": thetas[0], "thetas": thetas, "config": config.to_dict()}, out / "final_policy.pt")
    return {"theta": thetas[0], "thetas": thetas, "history": rows, "population": population,
            "samples_used": cac.env_steps, "wall_seconds": elapsed, "iterations": cac.iteration}


# --------------------------------------------------------------------------- evaluation
@torch.no_grad()
def monte_carlo(config: VehicleConfig, actor, *, runs: int | None = None, steps: int | None = None,
                seed: int | None = None) -> dict[str, torch.Tensor]:
    """The Fig. 9 evaluation: ``runs`` sample paths of ``steps`` steps from ``config.start``.

    Computed as :func:`safe_cce.evaluation.rollout_returns` does (same seeding: the env's
    generator and, in a forked torch RNG, the actor's draws; the same discounted sums), in one
    rollout that also keeps the positions.

    Returns:
        dict of tensors: ``"value_curve"`` ``[runs, steps]`` and ``"constraint_curve"``
        ``[runs, steps, K]`` (discounted sums up to each step), ``"value"`` ``[runs]``,
        ``"constraint"`` ``[runs, K]``, ``"x"`` / ``"y"`` ``[runs, steps + 1]`` (the path, start
        included), and over runs the means and standard errors ``"value_mean"``,
        ``"value_se"``, ``"constraint_mean"`` ``[K]``, ``"constraint_se"`` ``[K]`` (SE 0 for one run).
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    runs = config.mc_runs if runs is None else int(runs)
    steps = config.eval_steps if steps is None else int(steps)
    seed = config.seed if seed is None else int(seed)
    env = make_vehicle_env(config, runs, horizon=steps, seed=seed)
    env.set_seed(seed)
    with torch.random.fork_rng(), set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(seed)
        td = env.rollout(steps, actor, break_when_any_done=False)
    discount = env.gamma ** torch.arange(steps, dtype=torch.float64)
    value_curve = (td.get(("next", "reward"))[..., 0].double() * discount).cumsum(-1)
    constraint_curve = (td.get(("next", "cost")).double() * discount[:, None]).cumsum(-2)
    obs = torch.cat([td.get("observation")[:, :1], td.get(("next", "observation"))], dim=1).double()
    value, constraint = value_curve[:, -1], constraint_curve[:, -1]
    se = (lambda t: t.std(0) / math.sqrt(runs)) if runs > 1 else (lambda t: torch.zeros_like(t[0]))
    return {"value_curve": value_curve, "constraint_curve": constraint_curve, "value": value,
            "constraint": constraint, "x": obs[..., 0], "y": obs[..., 1],
            "value_mean": value.mean(), "value_se": se(value),
            "constraint_mean": constraint.mean(0), "constraint_se": se(constraint)}
