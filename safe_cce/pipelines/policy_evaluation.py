"""A policy file evaluated on its benchmark: exact V and G beside the LP optimum, and Monte Carlo returns.

``safe-cce evaluate`` is :func:`evaluate_policy_file` plus printing. The file is read with the
one schema of :mod:`safe_cce.trainers.policy_file` (its ``kind`` and ``benchmark`` fields); a
vehicle recipe's policy is rebuilt by :mod:`safe_cce.vehicle.pipeline` and run by its Monte Carlo.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

import torch

import safe_cce_envs as envs
from safe_cce.cmdp.report import optimum_reference, policy_report
from safe_cce.cmdp.solvers import solve_cmdp_lp
from safe_cce.modules.rollouts import mean_and_standard_error, rollout_returns, table_actor
from safe_cce.pipelines.checks import check_env_kwargs
from safe_cce.trainers.policy_file import load_policy_file, policy_kind, resolve_policy_path
from safe_cce.utils.attributes import optional_attribute
from safe_cce.utils.registry import MODEL_FILE_SUFFIXES

__all__ = ["evaluate_policy_file", "mean_and_standard_error"]  # the standard error lives in modules.rollouts


def evaluate_policy_file(
    path: str | Path,
    *,
    benchmark: str | None = None,
    env_kwargs: dict | None = None,
    monte_carlo: bool = False,
    episodes: int = 100,
    steps: int | None = None,
    seed: int | None = None,
    vehicle_monte_carlo: Callable[..., dict] | None = None,
) -> dict[str, Any]:
    """Evaluate a policy file on its benchmark (exact on finite ones; Monte Carlo otherwise or on request).

    Args:
        path: policy file or run folder.
        benchmark: the benchmark (default: the one in the file's config; a different one is refused), or a
            model file ``FILE.npz`` / ``FILE.pt`` of a finite CMDP to evaluate the policy's table on (e.g.
            the exact model of the env of your own a :func:`~safe_cce.pipelines.run_offline_cce` run used).
        env_kwargs: constructor arguments on top of those the policy was trained with.
        monte_carlo: also estimate V and G by ``episodes`` batched rollouts of ``steps`` steps
            (default: the horizon, or until gamma^t < 1e-6).
        seed: Monte Carlo seed (default 0, or the vehicle recipe's seed).
        vehicle_monte_carlo: how a vehicle recipe's file is run,
            :func:`safe_cce.vehicle.pipeline.vehicle_policy_monte_carlo` (passed in by ``safe-cce
            evaluate``: the vehicle pipeline is built on this layer, so this layer does not import it).

    Returns:
        dict with ``policy``, ``benchmark``, ``env_kwargs``, ``thresholds``; for a
        :func:`~safe_cce.pipelines.offline_cce.run_offline_cce` run on an env of your own (not a library
        benchmark) ``own_env`` True, ``certified`` and ``claim`` (what the held-out data said) and
        ``gamma``, nothing evaluated (there is no env here to run it on); on finite benchmarks
        ``value``, ``constraint``, ``feasible``, ``lp_value``, ``optimality_gap``, ...; with Monte
        Carlo ``monte_carlo = {episodes, steps, seed, value, value_sem, constraint, constraint_sem}``
        (``*_sem``: the standard error of the mean over the episodes).
    """
    file = resolve_policy_path(path)
    policy = load_policy_file(file)
    cfg = policy.get("config") if isinstance(policy.get("config"), dict) else {}
    vehicle_recipe = policy_kind(policy) == "vehicle"
    trained_on = policy.get("benchmark") or ("vehicle" if vehicle_recipe else cfg.get("benchmark"))
    name = benchmark or trained_on
    if name is None:
        raise ValueError(f"{file} does not say which benchmark it was trained on: pass --benchmark NAME.")
    model_file = policy.get("model_file") or cfg.get("model")
    if benchmark is not None and str(benchmark).endswith(MODEL_FILE_SUFFIXES):
        model_file, benchmark = benchmark, None  # a CMDP of the user's to evaluate it on (a table of an own env's run)
    if model_file is not None and benchmark is None:  # trained on a user's CMDP: rebuild it from its file
        return _evaluate_on_model_file(file, policy, cfg, model_file, env_kwargs or {}, monte_carlo, episodes, steps,
                                       seed)
    if name not in envs.BENCHMARKS and benchmark is None and "claim" in policy:
        # run_offline_cce's run on a TorchRL env of the user's own: no model or env here to run it on, but the
        # claim the data made of it (certified or not) is the file's to report
        problem = cfg.get("problem") or {}
        return {"policy": str(file), "benchmark": name, "own_env": True, "certified": bool(policy.get("certified")),
                "claim": policy["claim"], "thresholds": problem.get("thresholds"), "gamma": problem.get("gamma"),
                "env_kwargs": {}}
    if name not in envs.BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r}; choose one of {sorted(envs.BENCHMARKS)}.")
    if trained_on is not None and benchmark is not None and benchmark != trained_on:
        raise ValueError(f"{file} was trained on {trained_on!r}, not {benchmark!r} (drop --benchmark to use "
                         f"{trained_on!r}).")
    extra = dict(env_kwargs or {})
    kwargs = {**(cfg.get("env_kwargs") or {} if trained_on == name else {}), **extra}
    check_env_kwargs(name, kwargs)
    if vehicle_recipe:
        if vehicle_monte_carlo is None:
            raise ValueError(f"{file} is a vehicle recipe's policy: evaluate it with `safe-cce evaluate`, or pass "
                             "vehicle_monte_carlo=safe_cce.vehicle.pipeline.vehicle_policy_monte_carlo.")
        mc = vehicle_monte_carlo(policy, extra, episodes, steps, seed)
        return {"policy": str(file), "benchmark": "vehicle", "algorithm": "recipes.vehicle", "monte_carlo": mc,
                "env_kwargs": kwargs}
    return _evaluate_on(file, policy, cfg, name, kwargs, lambda **extra: envs.make(name, **kwargs, **extra),
                        monte_carlo, episodes, steps, seed)


def _evaluate_on_model_file(file: Path, policy: dict, cfg: dict, model_file: str, extra: dict, monte_carlo: bool,
                            episodes: int, steps: int | None, seed: int | None) -> dict[str, Any]:
    """A policy trained on a model file, evaluated on that file's CMDP (refused when the file changed since)."""
    from safe_cce_envs.model_file import load_model_file, model_digest

    model, thresholds = load_model_file(model_file)
    recorded = policy.get("model_digest")
    if recorded is not None and model_digest(model) != recorded:
        raise ValueError(f"{file} was trained on a model with content hash {recorded}, but {model_file} now holds one "
                         f"with hash {model_digest(model)}: restore the model file the run used, or retrain on it.")
    kwargs = {**(cfg.get("env_kwargs") or {}), **extra}
    alpha = kwargs.pop("alpha", thresholds.tolist())
    unknown = set(kwargs) - {"horizon", "seed"}
    if unknown:
        raise ValueError(f"a model file's CMDP takes env arguments alpha, horizon, seed; not {sorted(unknown)}.")
    name = str(policy.get("benchmark") or Path(model_file).stem)
    return _evaluate_on(file, policy, cfg, name, {**kwargs, "alpha": alpha, "model_file": str(model_file)},
                        lambda **more: envs.FiniteCMDPEnv(model, thresholds=alpha, **{**kwargs, **more}),
                        monte_carlo, episodes, steps, seed)


def _table_for(probs: torch.Tensor, model) -> torch.Tensor:
    """``probs [S, A]`` for a model of ``S' >= S`` states whose extra ones are absorbing and worth nothing
    (a toy-text env's model with its terminal state, :func:`~safe_cce.cmdp.toy_text.toy_text_model`): any
    action there is the same, so those rows are uniform. Anything else comes back as it is (and is refused
    by the exact evaluation, which names both shapes)."""
    S, A = probs.shape[0], probs.shape[-1]
    S_model, A_model = model.transition.shape[0], model.transition.shape[1]
    if (S, A) == (S_model, A_model):
        return probs
    extra = torch.arange(S, S_model)
    absorbing = (S < S_model and A == A_model
                 and bool((model.transition[extra][:, :, extra].diagonal(dim1=0, dim2=2) == 1).all())
                 and not bool(model.reward[extra].any()) and not bool(model.cost[extra].any()))
    if not absorbing:
        return probs  # the exact evaluation refuses it, naming both shapes
    return torch.cat([probs.double(), torch.full((S_model - S, A), 1.0 / A, dtype=torch.float64)])


def _evaluate_on(file: Path, policy: dict, cfg: dict, name: str, kwargs: dict, make, monte_carlo: bool, episodes: int,
                 steps: int | None, seed: int | None) -> dict[str, Any]:
    env = make()
    finite = isinstance(env, envs.FiniteCMDPEnv)
    result: dict[str, Any] = {"policy": str(file), "benchmark": name, "env_kwargs": kwargs,
                              "algorithm": policy.get("algorithm", "cce" if cfg else None),
                              "thresholds": env.thresholds.tolist(), "finite": finite,
                              "maximize": bool(getattr(optional_attribute(env, "model"), "maximize", True))}
    if "claim" in policy and policy.get("certificate") is None:
        # run_offline_cce's file (a user's env, evaluated here on its exact model): the claim it made
        result.update(claim=policy["claim"], certified=bool(policy.get("certified")))
    elif policy.get("algorithm") == "cce" and isinstance(policy.get("config"), dict) and "certify" in policy["config"]:
        result["certificate"] = policy.get("certificate")  # None: trained without one (certify=None)
    probs = policy.get("probs")
    if probs is not None and not isinstance(probs, torch.Tensor):
        raise ValueError(f"'probs' in {file} must be a tensor [S, A]; got {type(probs).__name__}.")
    if finite:
        if probs is None:
            raise ValueError(f"{file} has no 'probs' table: exact evaluation on a finite benchmark needs one [S, A].")
        model = env.model.to(dtype=torch.float64)
        probs = _table_for(probs, model)
        reference = optimum_reference(model, env.thresholds)
        report = policy_report(model, probs.double(), env.thresholds, reference, prefix="")
        result.update(value=report["exact_value"], constraint=report["exact_constraint"], feasible=report["feasible"],
                      lp_status=reference["lp"].status, unconstrained_value=solve_cmdp_lp(model, None).value,
                      **{k: report[k] for k in ("lp_value", "lp_constraint", "optimality_gap", "fraction_of_lp_optimum")})
    if not finite or monte_carlo:
        if probs is not None and not finite:
            raise ValueError(f"{file} holds a 'probs' table, but {name} has continuous states: save the policy "
                             "as {'actor': <TorchRL actor module>, 'config': {'benchmark': ...}} instead.")
        actor = table_actor(probs.float()) if probs is not None else policy["actor"]
        if not callable(actor):
            raise ValueError(f"'actor' in {file} is not callable (expected a TorchRL actor module).")
        if steps is None:
            steps = env.horizon if not finite else max(1, min(1000, math.ceil(math.log(1e-6) / math.log(env.gamma))))
        mc_env = make(batch_size=[episodes], horizon=max(steps, 1))
        seed = 0 if seed is None else seed
        ret = rollout_returns(mc_env, actor, steps, seed=seed)
        v, v_se = mean_and_standard_error(ret["value"].double())
        g, g_se = mean_and_standard_error(ret["constraint"].double())
        result["monte_carlo"] = {"episodes": episodes, "steps": steps, "seed": seed, "value": float(v),
                                 "value_sem": float(v_se), "constraint": g.tolist(), "constraint_sem": g_se.tolist()}
    return result
