"""Off-Pol-CCE and CAC on the straight-path vehicle (the paper's Fig. 9), end to end.

This module is the pipeline: :func:`run_vehicle_cce` / :func:`run_vehicle_cac` (checkpointed,
resumable training runs) and :func:`monte_carlo` (the Fig. 9 evaluation: discounted V and G
curves over sample paths). The pieces live beside their kin, each usable alone, and are
re-exported here:

- :class:`~safe_cce.vehicle.steering_behaviour.SteeringControllerBehaviour`: the behaviour policy mu, a
  feedback steering controller toward ``y = 0`` at the target speed, softened over the
  neighbouring grid actions and mixed with the uniform policy (every action has probability
  ``>= epsilon / A``); ``noiseless`` removes the noise.
- :func:`~safe_cce.vehicle.representations.vehicle_value_features` (phi(s) of the ETD critics,
  on :class:`~safe_cce.modules.features.SelectedFeatures`) and
  :func:`~safe_cce.vehicle.representations.vehicle_policy` (a
  :class:`~safe_cce.modules.policies.FactorizedPolicyNet` in a NeuralPopulation).
- :func:`~safe_cce.baselines.cloning.clone_behaviour` (behaviour cloning, CCE's and CAC's start),
  :class:`~safe_cce.prediction.reliable.ReliableEvaluator` (CEM's trust region).
- :class:`~safe_cce.vehicle.config.VehicleConfig` and its builders (env, behaviour, features,
  dataset, initial theta); :mod:`safe_cce.vehicle.online_gain_search` the online upper bound (a search
  over the controller's gains with the env as the oracle: online, not offline).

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
- Policy (``VehicleConfig.policy``): by default the behaviour's own controller family,
  :class:`~safe_cce.vehicle.representations.SteeringControllerPopulation` (log gains
  ``k_y, k_psi``, gain ``k_r``, log widths of the steering and speed distributions: 5
  parameters), so that CEM searches gains and noise directly; ``"network"`` is
  :class:`FactorizedPolicyNet`, a one-hidden-layer tanh MLP on the scaled
  ``(y, psi, v_x, v_y, r)`` whose joint logit of action ``(speed i, steering j)`` is
  ``speed_logit_i + steer_logit_j`` (8 x 5 + 8 + 9 x 23 = 255 parameters).
- Where the search starts (``VehicleConfig.init``): ETD estimates of policies far from the
  behaviour are biased, not just noisy (the uniform policy: ETD V = -3.5, G = 0; Monte Carlo
  V = -12.7, G = 1.57), so both methods start from the behaviour (``"clone"``: its gains and
  widths for the controller family, the cross-entropy fit for the network) and CEM keeps its
  samples in a trust region (:class:`ReliableEvaluator`: importance-weight ESS >= 0.3,
  estimates within the attainable range).
- Why the network policy does not beat the controller its data came from (issue 16,
  measured): the noiseless controller has V = -1.113; a softmax policy pays for its noise
  (the behaviour's own gains with the behaviour's steering width and deterministic speed:
  V = -1.16), and a policy better than -1.113 needs both larger gains and less noise, which
  costs importance-weight ESS: on a grid of 100 controllers (gains x steering width, seed-0
  data of 10 240 transitions) the best with ESS >= 0.4 has V = -1.12, with ESS >= 0.3
  V = -1.09, with ESS >= 0.1 V = -1.02 (the online gain search, no noise: -0.99).
  The defaults therefore lower the trust region to ESS 0.3, regularise the emphatic LSTD
  (ridge 1e-3: at ESS >= 0.25 the estimates' mean error over 22 random controllers falls from
  +0.09 to +0.02 and the best-estimated is the best), and collect 20 480 transitions (128
  cars; with 10 240, seed 2 settles on a policy of V = -1.35 estimated at -0.93).
- Budget: the paper runs 1e6 learning iterations; the defaults are 12 CE iterations of 48
  samples on 20 480 transitions and CAC with as many env samples.
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Callable

import torch

from safe_cce.cac import ConstrainedActorCritic
from safe_cce.trainers.policy_file import save_policy_file
from safe_cce.utils.schedules import PowerSchedule
from safe_cce.trainers.contract import estimate_row
from safe_cce.trainers.checkpoint import load_checkpoint
from safe_cce.baselines.cloning import clone_behaviour
from safe_cce.data.dataset import BehaviourDataset
from safe_cce.modules.features import SelectedFeatures
from safe_cce.modules.policies import FactorizedPolicyNet
from safe_cce.prediction.estimators import make_estimator, own_settings
from safe_cce.prediction.reliable import ReliableEvaluator
from safe_cce.pipelines.offline_cce import OfflineCCEConfig, OfflineProblem, make_cce_trainer, run_offline_cce
from safe_cce.trainers.runloop import RESUME_HINT, run_checkpointed, write_rows_csv
from safe_cce.vehicle.steering_behaviour import SteeringControllerBehaviour
from safe_cce.vehicle.config import (
    VEHICLE_START,
    VehicleConfig,
    initial_theta,
    make_behaviour,
    make_policy,
    make_value_features,
    make_vehicle_env,
    start_features,
    vehicle_dataset,
)
from safe_cce.vehicle.representations import vehicle_policy, vehicle_value_features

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
    "search_config",
    "vehicle_evaluator",
    "build_vehicle_cac",
    "run_vehicle_cac",
    "monte_carlo",
    "vehicle_policy_monte_carlo",
    "write_rows_csv",
    "ReliableEvaluator",
    "clone_behaviour",
    "make_behaviour",
    "make_value_features",
    "start_features",
    "initial_theta",
    "make_policy",
]


# settings that only the evaluation or only the other method reads: a resumed run may change them
_EVAL_FIELDS = ("mc_runs", "eval_steps")
_CCE_FIELDS = ("iterations", "samples", "elite_fraction", "init_std", "min_std", "smoothing", "std_smoothing",
               "covariance", "weighting", "infeasible_rank", "strict", "margin", "evaluator", "lam", "ridge",
               "min_ess", "value_floor", "constraint_ceiling", "chunk")
# the search settings VehicleConfig shares with OfflineCCEConfig
_SEARCH_FIELDS = ("seed", "iterations", "samples", "elite_fraction", "init_std", "min_std", "smoothing", "std_smoothing",
                  "covariance", "weighting", "infeasible_rank", "strict", "margin")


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
        raise FileExistsError(f"{out} already holds a run; {RESUME_HINT}")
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
def search_config(config: VehicleConfig) -> OfflineCCEConfig:
    """The vehicle's CE search as :class:`~safe_cce.pipelines.offline_cce.OfflineCCEConfig` (no hold-out:
    the vehicle's estimates are checked by Monte Carlo, Fig. 9)."""
    return OfflineCCEConfig(**{k: getattr(config, k) for k in _SEARCH_FIELDS}, evaluator=config.evaluator,
                            certify=None)


def vehicle_evaluator(config: VehicleConfig, num_constraints: int) -> Callable:
    """The evaluator factory of :func:`~safe_cce.pipelines.offline_cce.run_offline_cce` for the vehicle:
    the OPE method of ``config`` inside the :class:`ReliableEvaluator` trust region."""
    def factory(data, population, features, *, gamma, initial_features):
        ope = make_estimator(config.evaluator, data, population, features, gamma=gamma,
                             initial_features=initial_features,
                             **own_settings(config.evaluator, {"lam": config.lam, "ridge": config.ridge}))
        return ReliableEvaluator(ope, min_ess=config.min_ess, value_floor=config.value_floor,
                                 constraint_ceiling=[config.constraint_ceiling] * num_constraints, chunk=config.chunk)

    return factory


def build_vehicle_cce(config: VehicleConfig, dataset: BehaviourDataset, theta0: torch.Tensor | None = None):
    """Population, features, (reliable) evaluator and constrained-CEM trainer for ``config``.

    Returns:
        dict with ``population``, ``features``, ``evaluator`` (:class:`ReliableEvaluator`),
        ``trainer`` (:class:`~safe_cce.cem.ConstrainedCEM`) and ``thresholds``.
    """
    probe = make_vehicle_env(config, 1)
    population = make_policy(config, probe)
    features = make_value_features(config)
    problem = OfflineProblem.from_env(probe)
    evaluator = vehicle_evaluator(config, len(problem.thresholds))(
        dataset, population, features, gamma=probe.gamma, initial_features=start_features(features, config))
    mean = torch.zeros(population.param_dim) if theta0 is None else theta0.float()
    trainer = make_cce_trainer(evaluator, mean, problem, search_config(config))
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

    An instance of :func:`~safe_cce.pipelines.offline_cce.run_offline_cce`: the vehicle env, its
    policy family, value features, the ETD evaluator in the :class:`ReliableEvaluator` trust
    region (:func:`vehicle_evaluator`), ``beta``'s start features, no hold-out. Writes into
    ``out``: ``checkpoint.pt`` (after every iteration; ``resume=True`` continues from it exactly
    as the uninterrupted run would), ``metrics.csv`` (per iteration: the ETD estimates of the
    mean policy's V and G, ESS, ...), ``summary.json`` (the generic pipeline's),
    ``final_policy.pt`` (``{"theta", "config"}``) and ``dataset/`` when no dataset is passed.

    Args:
        config: the settings (``iterations`` may grow on resume; nothing else the search reads may change).
        out: output folder.
        dataset: the behaviour data (default: loaded from / collected into ``out/dataset``).
        theta0: the initial mean (default: :func:`initial_theta`); ignored on resume.
        resume, progress, on_iteration: as in :func:`safe_cce.pipelines.finite_cce.run_finite_cce`.

    Returns:
        dict with ``"theta"`` (the final mean ``[d]``), ``"history"`` (the metrics rows),
        ``"population"``, ``"samples_used"`` (dataset transitions), ``"wall_seconds"``,
        ``"iterations"`` and ``"best_feasible"`` (the trainer's record, or None).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    resuming = resume and (out / "checkpoint.pt").is_file()
    if dataset is None:
        dataset = vehicle_dataset(config, out / "dataset", progress=progress)
    probe = make_vehicle_env(config, 1)
    population = make_policy(config, probe)
    if theta0 is None:  # on resume the checkpoint's mean replaces it
        theta0 = torch.zeros(population.param_dim) if resuming else initial_theta(config, population, dataset)
    features = make_value_features(config)
    K = probe.num_constraints
    samples = len(dataset)
    # what the CCE run reads; the CAC and evaluation settings may change on resume
    others = [k for k in config.to_dict() if k.startswith("cac_") or k in _EVAL_FIELDS]
    res = run_offline_cce(
        probe, dataset, population, features, out, config=search_config(config),
        evaluator=vehicle_evaluator(config, K), initial_features=start_features(features, config), theta0=theta0,
        resume=resume, progress=progress, on_iteration=on_iteration, make_row=lambda m: _cce_row(m, K, samples),
        checkpoint_config=config.to_dict(), may_differ=("iterations", *others), desc="Off-Pol-CCE",
        policy_file={"kind": "vehicle", "benchmark": "vehicle", "config": config.to_dict()})
    best = res["trainer"].best_feasible
    best = None if best is None else {k: v.clone() for k, v in best.items()}
    return {"theta": res["theta"], "history": res["history"], "population": population, "samples_used": samples,
            "wall_seconds": res["wall_seconds"], "iterations": res["iterations"], "best_feasible": best}


# --------------------------------------------------------------------------- CAC
def build_vehicle_cac(config: VehicleConfig, theta0: torch.Tensor | None = None):
    """Env ``[2R]``, population, features and :class:`~safe_cce.cac.ConstrainedActorCritic` for ``config``."""
    R = config.cac_replicas
    if R < 1:
        raise ValueError(f"cac_replicas must be >= 1, got {R}.")
    env = make_vehicle_env(config, 2 * R)
    population = make_policy(config, env)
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
        population = make_policy(config, probe)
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
        row = {**estimate_row(m), "samples_used": int(m["env_steps"])}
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
    save_policy_file(out, kind="vehicle", benchmark="vehicle", algorithm="cac", config=config.to_dict(),
                     theta=thetas[0], thetas=thetas)
    return {"theta": thetas[0], "thetas": thetas, "history": rows, "population": population,
            "samples_used": cac.env_steps, "wall_seconds": elapsed, "iterations": cac.iteration}


# --------------------------------------------------------------------------- evaluation
@torch.no_grad()
def monte_carlo(config: VehicleConfig, actor, *, runs: int | None = None, steps: int | None = None,
                seed: int | None = None) -> dict[str, torch.Tensor]:
    """The Fig. 9 evaluation: ``runs`` sample paths of ``steps`` steps from ``config.start``.

    Computed as :func:`safe_cce.modules.rollouts.rollout_returns` does (same seeding: the env's
    generator and, in a forked torch RNG, the actor's draws; the same discounted sums), in one
    rollout that also keeps the positions.

    Returns:
        dict of tensors: ``"value_curve"`` ``[runs, steps]`` and ``"constraint_curve"``
        ``[runs, steps, K]`` (discounted sums up to each step), ``"value"`` ``[runs]``,
        ``"constraint"`` ``[runs, K]``, ``"x"`` / ``"y"`` ``[runs, steps + 1]`` (the path, start
        included), and over runs the means and standard errors ``"value_mean"``,
        ``"value_se"``, ``"constraint_mean"`` ``[K]``, ``"constraint_se"`` ``[K]`` (SE NaN for one run).
    """
    from safe_cce.modules.rollouts import mean_and_standard_error, rollout_returns

    runs = config.mc_runs if runs is None else int(runs)
    steps = config.eval_steps if steps is None else int(steps)
    seed = config.seed if seed is None else int(seed)
    env = make_vehicle_env(config, runs, horizon=steps, seed=seed)
    td = rollout_returns(env, actor, steps, seed=seed, with_path=True)
    value_curve, constraint_curve, obs = td["value_curve"], td["constraint_curve"], td["path"]
    value, constraint = td["value"], td["constraint"]
    se = lambda t: mean_and_standard_error(t)[1]  # noqa: E731
    return {"value_curve": value_curve, "constraint_curve": constraint_curve, "value": value,
            "constraint": constraint, "x": obs[..., 0], "y": obs[..., 1],
            "value_mean": value.mean(), "value_se": se(value),
            "constraint_mean": constraint.mean(0), "constraint_se": se(constraint)}


def vehicle_policy_monte_carlo(policy: dict, kwargs: dict, episodes: int, steps: int | None, seed: int | None) -> dict:
    """Monte Carlo V and G of a vehicle recipe's policy file (``policy``: the loaded dict), as
    ``safe-cce evaluate`` reports them (:func:`~safe_cce.pipelines.policy_evaluation.evaluate_policy_file`)."""
    try:
        # files written before the controller-family default have no "policy": they hold the network
        config = {"policy": "network", **policy["config"]}
        vc = VehicleConfig(**{**config, "env_kwargs": {**config.get("env_kwargs", {}), **kwargs}})
        population = make_policy(vc, make_vehicle_env(vc, 1))
    except TypeError as err:
        raise ValueError(f"cannot rebuild the vehicle recipe's policy ({err}); this safe_cce does not match the "
                         "recipe that wrote the file.") from None
    seed = vc.seed if seed is None else seed
    r = monte_carlo(vc, population.actor(policy["theta"]), runs=episodes, steps=steps, seed=seed)
    return {"episodes": episodes, "steps": int(r["value_curve"].shape[-1]), "seed": seed,
            "value": float(r["value_mean"]), "value_sem": float(r["value_se"]),
            "constraint": r["constraint_mean"].tolist(), "constraint_sem": r["constraint_se"].tolist(),
            "start_state": list(vc.start)}
