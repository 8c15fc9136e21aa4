"""The one CAC pipeline (run_finite_cac): its policy convention, its step budget, old policy files."""
from __future__ import annotations

import json

import pytest
import torch

from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.pipelines.finite_cac import FiniteCACConfig, run_finite_cac, train_finite_cac
from safe_cce.trainers.policy_file import load_policy_file


def test_total_steps_are_honoured_exactly_with_a_short_last_iteration(tmp_path):
    config = FiniteCACConfig(benchmark="threshold_mdp", steps_per_iteration=40, total_steps=100, replicas=1)
    summary = run_finite_cac(config, tmp_path / "run")
    assert summary["iterations"] == 3 and summary["steps_per_copy"] == 100  # 40 + 40 + 20
    assert summary["env_steps"] == 100 * 2  # nominal and perturbed copy


def test_the_learned_policy_is_the_mean_of_the_replicas(tmp_path):
    import safe_cce_envs as envs

    run = train_finite_cac(FiniteCACConfig(benchmark="threshold_mdp", iterations=2, steps_per_iteration=30,
                                           replicas=3), tmp_path / "run")
    tables, summary = run["replica_tables"], run["summary"]
    assert tables.shape[0] == 3 and torch.equal(run["policy"], tables.mean(0))
    exact = evaluate_policy(envs.make("threshold_mdp").model.to(dtype=torch.float64), tables.mean(0))
    assert summary["final_exact_value"] == pytest.approx(float(exact["value"]), abs=1e-12)
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["final_exact_value"] == summary["final_exact_value"]
    saved = load_policy_file(tmp_path / "run")
    assert torch.equal(saved["probs"], run["policy"].float()) and saved["replica_probs"].shape == tables.shape


def test_old_policy_files_name_the_replicas_probs_replicas(tmp_path):
    old = {"format_version": 1, "kind": "table", "benchmark": "threshold_mdp", "algorithm": "cac", "config": {},
           "probs": torch.full((400, 4), 0.25), "probs_replicas": torch.full((2, 400, 4), 0.25)}
    torch.save(old, tmp_path / "final_policy.pt")
    loaded = load_policy_file(tmp_path)
    assert "probs_replicas" not in loaded and loaded["replica_probs"].shape == (2, 400, 4)
