"""The constrained actor-critic (CAC) on a finite benchmark, end to end, checkpointed every iteration.

``run_finite_cac(config, out)`` is the online sibling of
:func:`safe_cce.pipelines.finite_cce.run_finite_cce`: it writes the same files (``metrics.csv``,
``summary.json``, ``final_policy.pt``, ``checkpoint.pt``) and resumes exactly. It is the one CAC
pipeline: ``safe-cce train cac``, the sweep's ``cac`` method and the Fig. 8 recipe run it.

The learned policy of R replicas (one convention everywhere): the state-wise mean of the
replicas' policy tables. Every replica's env steps are counted in the run's samples, so its
policy is the one that uses them all (replica 0 alone would be charged R times the samples it
learned from); each replica's own exact V and G are reported beside it. With one replica the
two readings agree. The policy file holds it as ``"probs"`` and the replicas' tables as
``"replica_probs"`` (files written before, by ``train cac``, hold replica 0 as ``"probs"`` and
the tables as ``"probs_replicas"``: :func:`~safe_cce.trainers.policy_file.load_policy_file`
reads that key as ``"replica_probs"``).
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch

from safe_cce.cac import ConstrainedActorCritic, PowerSchedule
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.cmdp.report import optimum_reference, policy_report
from safe_cce.modules.features import OneHotFeatures
from safe_cce.trainers.policy_file import save_policy_file
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.trainers.runloop import open_run, restore_trainer, run_checkpointed, run_lock
from safe_cce.pipelines.checks import check_cac_config
from safe_cce.trainers.contract import estimate_row

__all__ = ["FiniteCACConfig", "run_finite_cac", "train_finite_cac"]


@dataclass
class FiniteCACConfig:
    """Settings of one constrained actor-critic run on a finite benchmark (JSON-serialisable).

    Args:
        benchmark, env_kwargs: the benchmark and its constructor arguments (e.g. ``horizon``, after
            which every copy restarts from beta, and ``env_seed``).
        seed: seeds the trainer's action and perturbation draws.
        iterations: trainer steps; each runs ``steps_per_iteration`` env steps of every copy.
        steps_per_iteration: env steps per iteration.
        total_steps: when set, the run's length in env steps of every copy instead of
            ``iterations``: ``ceil(total_steps / steps_per_iteration)`` iterations, the last one
            shortened so that exactly ``total_steps`` are taken.
        replicas: independent CAC replicas R (the env runs 2R copies: nominal and perturbed).
        actor_every: env steps between actor moves.
        actor_scale: the actor's step size ``b(n) = actor_scale (1e4 / (1e4 + n))^0.7``.
        perturbation: SPSA perturbation delta.
        theta_max: theta box half-width.
        lambda_max: multiplier cap.
        model: a model file of your own CMDP (``.pt`` / ``.npz``, see :mod:`safe_cce_envs.model_file`) in place
            of the named benchmark (``benchmark`` then only names it).

    The trainer is :class:`~safe_cce.cac.ConstrainedActorCritic` with its default step-size schedules.

    Examples:
        >>> FiniteCACConfig(iterations=3).to_dict()["iterations"]
        3
    """

    benchmark: str = "random_mdp"
    env_kwargs: dict = field(default_factory=dict)
    seed: int = 0
    iterations: int = 100
    steps_per_iteration: int = 1000
    total_steps: int | None = None
    replicas: int = 1
    actor_every: int = 100
    actor_scale: float = 15.0
    perturbation: float = 1.5
    theta_max: float = 3.0
    lambda_max: float = 100.0
    model: str | None = None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def run_finite_cac(config: FiniteCACConfig, out: str | Path, *, resume: bool = False, progress: bool = False) -> dict:
    """Run (or resume) CAC on a finite benchmark, writing the same files as ``run_finite_cce``.

    ``metrics.csv`` has per iteration the env steps used, the critics' estimates, the
    multipliers and the exact V and G of the nominal policies (mean over replicas);
    ``final_policy.pt`` holds ``"probs"`` (the mean of the replicas' tables, see the module doc)
    and ``"replica_probs"``. The checkpoint (every iteration) includes the env's state and
    generators, so a resumed run continues exactly.

    Returns:
        the summary dict (also written to ``out/summary.json``).
    """
    return train_finite_cac(config, out, resume=resume, progress=progress)["summary"]


def train_finite_cac(config: FiniteCACConfig, out: str | Path, *, resume: bool = False,
                     progress: bool = False) -> dict:
    """:func:`run_finite_cac`, also handing back the learned tables in float64.

    Returns:
        dict with ``"summary"`` (:func:`run_finite_cac`'s), ``"policy"`` ``[S, A]`` (the mean
        of the replicas' tables) and ``"replica_tables"`` ``[R, S, A]``.
    """
    out = Path(out)
    check_cac_config(config)
    with run_lock(out):  # one run at a time in a folder
        return _train_finite_cac(config, out, resume=resume, progress=progress)


def _train_finite_cac(config: FiniteCACConfig, out: Path, *, resume: bool, progress: bool) -> dict:
    from safe_cce.pipelines.finite_cce import make_finite_env, model_record

    state = open_run(out, config.to_dict(), algorithm="cac", resume=resume, defaults=FiniteCACConfig().to_dict(),
                     may_differ=("iterations", "total_steps"))
    rows = state["rows"] if state is not None else []
    env = make_finite_env(config, batch_size=[2 * config.replicas])
    ckpt_path = out / "checkpoint.pt"
    S, K = env.num_states, env.num_constraints
    features = OneHotFeatures(S)
    cac = ConstrainedActorCritic(
        env, SoftmaxPopulation(features, env.num_actions), features, seed=config.seed, actor_every=config.actor_every,
        steps_per_iteration=config.steps_per_iteration, perturbation=config.perturbation,
        theta_max=config.theta_max, lambda_max=config.lambda_max,
        actor_step=PowerSchedule(config.actor_scale, 0.7, 1e4),
    )
    if state is not None:
        restore_trainer(cac, state, ckpt_path)
    out.mkdir(parents=True, exist_ok=True)
    elapsed = state["elapsed"] if state is not None else 0.0
    model64 = env.model.to(dtype=torch.float64)
    iterations, next_chunk = config.iterations, None
    if config.total_steps is not None:
        chunk = config.steps_per_iteration
        iterations = math.ceil(config.total_steps / chunk)

        def next_chunk(_row=None) -> None:  # the last iteration ends at total_steps
            cac.steps_per_iteration = max(1, min(chunk, config.total_steps - cac.num_updates))

        next_chunk()

    def make_row(m) -> dict:
        exact = evaluate_policy(model64, cac.policy_table(S).double())
        row = {**estimate_row(m), "env_steps": int(m["env_steps"])}
        row["exact_value"] = float(exact["value"].mean())
        row.update({f"exact_constraint_{k}": float(exact["constraint"][..., k].mean()) for k in range(K)})
        row.update({f"multiplier_{k}": float(m["multiplier"][k]) for k in range(K)})
        return row

    elapsed = run_checkpointed(
        cac, iterations, ckpt_path, config=config.to_dict(), make_row=make_row, rows=rows,
        elapsed=elapsed, metrics_csv=out / "metrics.csv", progress=progress, desc=f"cac {config.benchmark}",
        algorithm="cac", on_iteration=next_chunk,
    )

    tables = cac.policy_table(S).double()
    policy = tables.mean(0)  # the learned policy of the replicas (module doc)
    final = evaluate_policy(model64, tables)
    est = cac.replica_estimates()
    summary = {
        "benchmark": config.benchmark, "algorithm": "cac", "config": config.to_dict(), "env": env.config,
        "seed": config.seed, "iterations": cac.iteration, "env_steps": cac.env_steps,
        "steps_per_copy": cac.num_updates, "wall_seconds": elapsed,
        **policy_report(model64, policy, env.thresholds, optimum_reference(model64, env.thresholds)),
        "replica_exact_values": [float(v) for v in final["value"]],
        "replica_exact_constraints": final["constraint"].tolist(),
        # the critics' own estimates and the multipliers: the mean over replicas, and each replica's
        "estimated_value": float(est["value_estimate"].mean()),
        "estimated_constraint": est["constraint_estimate"].mean(0).tolist(),
        "final_multiplier": cac.multiplier.mean(0).tolist(),
        "replica_multipliers": cac.multiplier.tolist(),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    save_policy_file(out, kind="table", benchmark=config.benchmark, algorithm="cac", config=config.to_dict(),
                     probs=policy, replica_probs=tables.float(), theta=cac.theta.clone(),
                     multiplier=cac.multiplier.clone(), **model_record(env))
    return {"summary": summary, "policy": policy, "replica_tables": tables}
