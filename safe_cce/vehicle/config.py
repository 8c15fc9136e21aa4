"""The vehicle experiment's settings (:class:`VehicleConfig`) and what they build: the env with
``beta`` on one start state, the behaviour policy, the value features, the behaviour dataset
and the initial policy parameters. The training runs are in :mod:`safe_cce.vehicle.pipeline`.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import torch

import safe_cce_envs as envs
from safe_cce.baselines.cloning import clone_behaviour
from safe_cce.data.dataset import BehaviourDataset, collect
from safe_cce.data.torchrl_dataset import load_or_collect
from safe_cce.modules.features import StateFeatures
from safe_cce.modules.policies import PolicyPopulation
from safe_cce.vehicle.steering_behaviour import SteeringControllerBehaviour
from safe_cce.vehicle.representations import SteeringControllerPopulation, vehicle_policy, vehicle_value_features

__all__ = ["VEHICLE_START", "VehicleConfig", "make_vehicle_env", "make_behaviour", "make_value_features",
           "start_features", "vehicle_dataset", "make_policy", "initial_theta"]

# (x, y, psi, v_x, v_y, r): 20 cm off the line, heading 0.3 rad away from it, at half the target speed
VEHICLE_START = (0.0, 0.2, 0.3, 0.5, 0.0, 0.0)


@dataclass
class VehicleConfig:
    """Settings of the vehicle experiment (all JSON-serialisable).

    Problem and data:
        seed: seeds data collection, cloning, CEM, CAC and the Monte Carlo evaluation.
        env_kwargs: extra :class:`~safe_cce_envs.vehicle.env.StraightPathNavigation` arguments (``friction``,
            ``params``, grids, ``thresholds``, ``gamma``, ...).
        start: the start state of ``beta`` (:data:`VEHICLE_START`).
        train_horizon: steps before a training episode (behaviour data, CAC) restarts.
        data_envs, data_steps: the behaviour dataset has ``data_envs * data_steps`` transitions.
        epsilon, gains, steer_width, speed_width: the behaviour policy
            (:class:`SteeringControllerBehaviour`).

    Representations:
        features, centers, order: value features (:func:`vehicle_value_features`).
        policy: the policy class both methods search (:func:`make_policy`): ``"controller"``
            (default: the behaviour's controller family with free gains and noise widths,
            :class:`~safe_cce.vehicle.representations.SteeringControllerPopulation`, 5
            parameters) or ``"network"`` (the MLP softmax of :func:`vehicle_policy`, 255).
        hidden, factorized, temperature: the network policy (:func:`vehicle_policy`).
        init: ``"clone"`` (default: the behaviour; for the network fitted by cross-entropy on
            the data, for the controller family its own gains and widths without the uniform
            mixing, read from the behaviour's description), ``"zeros"`` (the uniform policy for
            the network, the paper's start; unit gains and widths for the controller) or
            ``"network"`` (the network's random init); CCE's initial mean and CAC's initial
            theta. clone_steps: Adam steps of the network fit.

    Off-Pol-CCE:
        iterations, samples, elite_fraction: M, n_j, rho.
        init_std, min_std, smoothing, std_smoothing, covariance: the search distribution.
        weighting, infeasible_rank, strict: elite selection and weights.
        margin: CEM selects against ``alpha - margin``.
        evaluator, lam, ridge: the OPE method (closed-form ETD by default), lambda, ridge (1e-3:
            regularising the emphatic LSTD system removes most of the estimates' optimism at
            low ESS, see the README's Fig. 9 notes).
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
    data_envs: int = 128
    data_steps: int = 160
    epsilon: float = 0.2
    gains: list = field(default_factory=lambda: [2.0, 1.0, 0.0])
    steer_width: float = 0.4 / 6
    speed_width: float = 0.5
    features: str = "rbf"
    centers: list = field(default_factory=lambda: [5, 5, 3])
    order: int = 4
    policy: str = "controller"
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
    ridge: float = 1e-3
    min_ess: float = 0.3
    value_floor: float = -100.0
    constraint_ceiling: float = 8.0
    chunk: int = 16
    cac_steps: int = 10240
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
    """The behaviour dataset: loaded from ``path`` if one is saved there (and checked against ``config``), else
    collected (and saved): :func:`safe_cce.data.torchrl_dataset.load_or_collect`."""

    def check(ds: BehaviourDataset, path: Path) -> None:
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

    def collect_data() -> BehaviourDataset:
        env = make_vehicle_env(config, config.data_envs)
        return collect(env, make_behaviour(config, env), config.data_steps, seed=config.seed, progress=progress,
                       metadata={"start": list(config.start), "train_horizon": config.train_horizon})

    return load_or_collect(path, collect_data, check=check)


def make_policy(config: VehicleConfig, env) -> PolicyPopulation:
    """The policy population both methods search (``config.policy``)."""
    if config.policy == "controller":
        return SteeringControllerPopulation.from_env(env)
    if config.policy == "network":
        return vehicle_policy(env, hidden=config.hidden, factorized=config.factorized,
                              temperature=config.temperature, seed=config.seed)
    raise ValueError(f"policy must be 'controller' or 'network', got {config.policy!r}.")


def initial_theta(config: VehicleConfig, population: PolicyPopulation, dataset: BehaviourDataset | None) -> torch.Tensor:
    """The starting parameters ``[d]`` of both methods (see ``VehicleConfig.init``)."""
    if isinstance(population, SteeringControllerPopulation):
        if config.init == "clone":
            return population.behaviour_theta(gains=config.gains, steer_width=config.steer_width,
                                              speed_width=config.speed_width)
        if config.init == "zeros":
            return torch.zeros(population.param_dim)
        raise ValueError(f"init must be 'clone' or 'zeros' for the controller policy, got {config.init!r}.")
    if config.init == "zeros":
        return torch.zeros(population.param_dim)
    if config.init == "network":
        return population.initial_theta().clone()
    if config.init == "clone":
        if dataset is None:
            raise ValueError("init='clone' needs the behaviour dataset.")
        return clone_behaviour(population, dataset, steps=config.clone_steps, seed=config.seed)
    raise ValueError(f"init must be 'clone', 'zeros' or 'network', got {config.init!r}.")


