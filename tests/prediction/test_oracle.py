"""The exact (oracle) evaluator: exact V and G of a whole population, and CEM driven by it."""
from __future__ import annotations

import csv

import pytest
import torch
from tensordict import TensorDict

import safe_cce_envs as envs
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.pipelines.config import FiniteCCEConfig
from safe_cce.pipelines.finite_cce import build_finite_cce, run_finite_cce
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction import ExactEvaluator
from safe_cce.cmdp.solvers import solve_cmdp_lp


def _setup(name="threshold_mdp", **kw):
    env = envs.make(name, **kw)
    pop = SoftmaxPopulation(OneHotFeatures(env.num_states), env.num_actions)
    return env, pop


def test_population_values_equal_one_linear_solve_per_policy():
    env, pop = _setup("random_mdp")
    theta = torch.randn(5, pop.param_dim, generator=torch.Generator().manual_seed(0))
    out = ExactEvaluator(env.model, pop, chunk=2)(theta)  # chunks of 2 must not change anything
    model = env.model.to(dtype=torch.float64)
    for n in range(5):
        pi = pop.probs_table(theta[n:n + 1], env.num_states)[0].double()
        # independent truth: (I - gamma P_pi) v = r_pi, V = beta . v
        P_pi = torch.einsum("sa,sat->st", pi, model.transition)
        r_pi = (pi * model.reward).sum(-1)
        c_pi = (pi * model.cost[..., 0]).sum(-1)
        A = torch.eye(env.num_states, dtype=torch.float64) - model.gamma * P_pi
        v, g = torch.linalg.solve(A, r_pi), torch.linalg.solve(A, c_pi)
        assert out["value"][n].item() == pytest.approx(float(model.initial @ v), rel=1e-6)
        assert out["constraint"][n, 0].item() == pytest.approx(float(model.initial @ g), rel=1e-6)


def test_lp_policy_evaluates_to_the_lp_optimum_and_tensordict_input_is_filled():
    env, pop = _setup()
    lp = solve_cmdp_lp(env.model.to(dtype=torch.float64), env.thresholds.double())
    theta = lp.policy.clamp_min(1e-12).log().t().reshape(1, -1).float()  # [A, S] layout
    td = ExactEvaluator(env.model, pop)(TensorDict({"theta": theta}, batch_size=[1]))
    assert td["value"].item() == pytest.approx(50.0, abs=1e-3)
    assert td["constraint"][0, 0].item() == pytest.approx(0.0, abs=1e-3)


def test_bad_population_and_chunk_are_rejected():
    env, pop = _setup()
    with pytest.raises(TypeError, match="probs_table"):
        ExactEvaluator(env.model, object())
    with pytest.raises(ValueError, match="chunk"):
        ExactEvaluator(env.model, pop, chunk=0)
    with pytest.raises(ValueError):
        ExactEvaluator(env.model, pop)(torch.zeros(2, pop.param_dim + 1))


def test_pipeline_with_the_exact_evaluator_uses_no_data_and_tracks_exact_values(tmp_path):
    cfg = FiniteCCEConfig(benchmark="threshold_mdp", iterations=3, samples=20, evaluator="exact")
    assert build_finite_cce(cfg)["dataset"] is None
    s = run_finite_cce(cfg, tmp_path)
    assert s["dataset_transitions"] == 0 and not (tmp_path / "dataset").exists()
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    # the estimate IS the exact value: the two columns agree at every iteration
    for r in rows:
        assert float(r["estimated_value"]) == pytest.approx(float(r["exact_value"]), rel=1e-6)
        assert float(r["estimated_constraint_0"]) == pytest.approx(float(r["exact_constraint_0"]), abs=1e-6)


def test_unknown_evaluator_is_rejected_with_the_choices():
    with pytest.raises(ValueError, match="evaluator must be one of"):
        build_finite_cce(FiniteCCEConfig(evaluator="etd-lsdt"))
