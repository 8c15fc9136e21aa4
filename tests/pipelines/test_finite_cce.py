"""The finite-benchmark pipeline: outputs, exact resume, and corrupt-checkpoint detection."""
from __future__ import annotations

import csv
import json

import pytest
import torch

from safe_cce.trainers.checkpoint import CheckpointError
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.pipelines.config import FiniteCCEConfig
from safe_cce.pipelines.finite_cce import run_finite_cce

import safe_cce_envs as envs


def _config(**kw):
    base = dict(benchmark="threshold_mdp", iterations=4, samples=20, data_steps=2000, seed=3, evaluator="etd-lstd")
    base.update(kw)
    return FiniteCCEConfig(**base)


def test_outputs_are_written_and_consistent(tmp_path):
    summary = run_finite_cce(_config(), tmp_path / "run")
    out = tmp_path / "run"
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4]
    assert {"estimated_value", "exact_value", "estimated_constraint_0", "exact_constraint_0"} <= set(rows[0])
    saved = json.loads((out / "summary.json").read_text())
    assert saved["lp_value"] == pytest.approx(50.0) and saved["iterations"] == 4
    policy = torch.load(out / "final_policy.pt")
    assert policy["probs"].shape == (400, 4)
    # the summary's exact numbers are those of the saved policy table
    model = envs.make("threshold_mdp").model.to(dtype=torch.float64)
    exact = evaluate_policy(model, policy["probs"].double())
    assert float(exact["value"]) == pytest.approx(summary["final_exact_value"], abs=1e-4)
    # the rows follow the search's policy; the saved one is the certified candidate (or the fallback)
    assert float(rows[-1]["exact_value"]) == pytest.approx(summary["search_exact_value"], abs=1e-4)
    cert = summary["certificate"]
    chosen = {r["label"]: r for r in cert["candidates"]}.get(cert["choice"])
    assert cert["certified"] == (chosen is not None and chosen["certified"])
    # the final estimate is the last row's estimate, with its bootstrap std beside the margin
    est = saved["final_estimate"]
    assert est["value"] == pytest.approx(float(rows[-1]["estimated_value"]), rel=1e-6)
    # (this run's data is one trajectory, so there is nothing to redraw: said, not faked)
    assert "single trajectory" in est["bootstrap_skipped"] and "value_sd" not in est


def test_resume_equals_uninterrupted(tmp_path):
    full = run_finite_cce(_config(iterations=5), tmp_path / "full")
    run_finite_cce(_config(iterations=2), tmp_path / "part")
    resumed = run_finite_cce(_config(iterations=5), tmp_path / "part", resume=True)
    a = list(csv.DictReader(open(tmp_path / "full" / "metrics.csv")))
    b = list(csv.DictReader(open(tmp_path / "part" / "metrics.csv")))
    drop = lambda r: {k: v for k, v in r.items() if k != "wall_seconds"}  # noqa: E731
    assert [drop(r) for r in a] == [drop(r) for r in b]
    assert resumed["final_exact_value"] == full["final_exact_value"]
    pa, pb = (torch.load(tmp_path / d / "final_policy.pt")["theta"] for d in ("full", "part"))
    assert torch.equal(pa, pb)


def test_resume_refuses_other_config_and_existing_run(tmp_path):
    run_finite_cce(_config(iterations=1), tmp_path / "r")
    with pytest.raises(ValueError, match="different configuration"):
        run_finite_cce(_config(iterations=2, samples=30), tmp_path / "r", resume=True)
    with pytest.raises(FileExistsError, match="resume"):
        run_finite_cce(_config(iterations=2), tmp_path / "r")


def test_corrupt_checkpoint_is_detected(tmp_path):
    run_finite_cce(_config(iterations=1), tmp_path / "r")
    ckpt = tmp_path / "r" / "checkpoint.pt"
    ckpt.write_bytes(ckpt.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        run_finite_cce(_config(iterations=2), tmp_path / "r", resume=True)


def test_library_refuses_a_dataset_of_another_model(tmp_path):
    """The check lives in build_finite_cce, so library users get it too (not only the CLI)."""
    from safe_cce.data.dataset import collect
    from safe_cce.data.torchrl_dataset import make_behaviour
    from safe_cce.pipelines.finite_cce import build_finite_cce

    env = envs.make("chain_walk", seed=1, batch_size=[4], horizon=20)
    collect(env, make_behaviour("uniform", env), 20, seed=0).save(tmp_path / "seed1")
    with pytest.raises(ValueError, match=r"another chain_walk model.*'seed': \(1, 0\)"):
        build_finite_cce(FiniteCCEConfig(benchmark="chain_walk", dataset=str(tmp_path / "seed1")))
    with pytest.raises(ValueError, match="collected on 'chain_walk', not 'threshold_mdp'"):
        build_finite_cce(FiniteCCEConfig(benchmark="threshold_mdp", dataset=str(tmp_path / "seed1")))
    # the same model with another discount, threshold or horizon is fine
    parts = build_finite_cce(FiniteCCEConfig(benchmark="chain_walk", env_kwargs={"seed": 1, "gamma": 0.9, "alpha": [7.0]},
                                             dataset=str(tmp_path / "seed1")))
    assert len(parts["dataset"]) == 80


def test_bootstrap_setting_is_checked_before_training(tmp_path):
    from safe_cce.pipelines.finite_cce import build_finite_cce

    with pytest.raises(ValueError, match="bootstrap must be 0"):
        build_finite_cce(_config(bootstrap=1))
    s = run_finite_cce(_config(bootstrap=0, iterations=1), tmp_path / "off")
    assert "value_sd" not in s["final_estimate"]
    s = run_finite_cce(_config(iterations=1, data_envs=8, data_steps=200), tmp_path / "on")
    assert s["final_estimate"]["bootstrap_replicates"] == 20 and s["final_estimate"]["value_sd"] > 0


def test_cross_fit_searches_both_parts_resumes_exactly_and_certifies_only_the_feasible(tmp_path):
    """cross_fit=True: a second search on the held-out part, in out/cross_fit (its own rows and
    checkpoint), whose candidates are certified on the search part. A run stopped after 2
    iterations and resumed to 4 ends where the uninterrupted one does (both folds' rows, the
    certificate); the certificate holds both folds' candidates; when it says certified, the
    returned policy's exact G meets alpha."""
    cfg = dict(evaluator="tabular", data_steps=20, data_envs=100, iterations=4, cross_fit=True, bootstrap=0)
    full = run_finite_cce(_config(**cfg), tmp_path / "full")
    run_finite_cce(_config(**{**cfg, "iterations": 2}), tmp_path / "part")
    resumed = run_finite_cce(_config(**cfg), tmp_path / "part", resume=True)
    drop = lambda r: {k: v for k, v in r.items() if k != "wall_seconds"}  # noqa: E731
    for folder in ("", "cross_fit"):
        a, b = (list(csv.DictReader(open(tmp_path / d / folder / "metrics.csv"))) for d in ("full", "part"))
        assert [int(r["iteration"]) for r in a] == [1, 2, 3, 4] and [drop(r) for r in a] == [drop(r) for r in b]
    assert full["certificate"]["candidates"] == resumed["certificate"]["candidates"]
    cross_rows = list(csv.DictReader(open(tmp_path / "full" / "cross_fit" / "metrics.csv")))
    assert float(cross_rows[-1]["exact_value"]) == pytest.approx(full["cross_fit_search_exact_value"], abs=1e-4)
    cert = full["certificate"]
    assert {r["fold"] for r in cert["candidates"]} == {0, 1} and cert["data"]["folds"] == 2
    model = envs.make("threshold_mdp").model.to(dtype=torch.float64)
    probs = torch.load(tmp_path / "full" / "final_policy.pt")["probs"].double()
    if cert["certified"]:
        assert float(evaluate_policy(model, probs)["constraint"][0]) <= full["thresholds"][0] + 1e-9
    returned = float(evaluate_policy(model, probs)["value"])
    assert full["final_exact_value"] == pytest.approx(returned, abs=1e-5)  # the saved table is float32
    assert full["optimality_gap"] == pytest.approx(full["final_exact_value"] - full["lp_value"], abs=1e-9)
    for prefix in ("search_", "cross_fit_search_"):
        assert full[f"{prefix}optimality_gap"] == pytest.approx(full[f"{prefix}exact_value"] - full["lp_value"], abs=1e-9)


@pytest.mark.parametrize("name", ["lstdq", "lstdq-dr"])
def test_lstdq_evaluators_estimate_the_exact_values_of_a_fixed_policy(name):
    """`--evaluator lstdq-dr` builds LSTDQ's doubly robust correction (from the data's own starts),
    `lstdq` LSTDQ alone: both within 4 of their standard errors of the exact V and G of a fixed policy."""
    from safe_cce.pipelines.finite_cce import build_finite_cce

    cfg = FiniteCCEConfig(benchmark="scarce_cmdp", evaluator=name, certify=None, confidence=None, iterations=1,
                          samples=12, data_envs=200, data_steps=50, seed=1)
    parts = build_finite_cce(cfg)
    ev, env = parts["evaluator"], parts["env"]
    assert ev.correction == {"lstdq": None, "lstdq-dr": "doubly_robust"}[name]
    theta = 0.3 * torch.randn(3, parts["population"].param_dim, generator=torch.Generator().manual_seed(0))
    out = ev(theta)
    tables = parts["population"].probs_table(theta.double(), env.num_states)
    exact = evaluate_policy(env.model, tables)
    for est, std, truth in ((out["value"], out["value_std"], exact["value"]),
                            (out["constraint"][:, 0], out["constraint_std"][:, 0], exact["constraint"][:, 0])):
        assert ((est.double() - truth).abs() <= 4 * std.double() + 1e-6).all(), (name, est, truth, std)


def test_a_users_model_refuses_a_discount_of_its_own_saying_where_gamma_lives():
    """`safe-cce train cce model.npz --gamma 0.8` put gamma into env_kwargs, which a user's model
    refused as an unknown env argument; the message now says the discount is the model's."""
    from safe_cce.pipelines.finite_cce import make_finite_env

    model = envs.make("threshold_mdp").model
    cfg = FiniteCCEConfig(benchmark="mine", env_kwargs={"alpha": [1.0], "gamma": 0.8})
    with pytest.raises(ValueError, match=r"keeps its own discount \(gamma = 0.9.*drop --gamma"):
        make_finite_env(cfg, model)
    with pytest.raises(ValueError, match=r"not \['colour'\]"):
        make_finite_env(FiniteCCEConfig(benchmark="mine", env_kwargs={"alpha": [1.0], "colour": 1}), model)
