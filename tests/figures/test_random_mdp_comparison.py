"""The Fig. 8 recipe (CAC vs Off-Pol-CCE vs value iteration on the Random MDP) end to end, tiny."""
from __future__ import annotations

import csv
import json

import pytest
import torch

import safe_cce_envs as envs
from safe_cce.figures import random_mdp_comparison as recipe
from safe_cce.data.dataset import BehaviourDataset
from safe_cce.cmdp.exact import evaluate_policy

TINY = ["--cce-iterations", "2", "--samples", "12", "--data-steps", "50", "--data-envs", "4",
        "--cac-replicas", "2", "--cac-checkpoint-every", "200", "--eval-paths", "50", "--no-progress"]


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)  # the recipe sets --threads (default 1)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fig8")
    summary = recipe.main([*TINY, "--cac-steps", "400", "--out", str(out)])
    return out, summary


def test_outputs_and_sample_counts(tiny_run):
    out, summary = tiny_run
    for name in ("metrics.csv", "summary.json", "fig8a_cost_to_go.png", "fig8b_constraint_return.png",
                 "cce/final_policy.pt", "cce/checkpoint.pt", "cac/checkpoint.pt", "cac/final_policy.pt"):
        assert (out / name).is_file(), name
    assert json.loads((out / "summary.json").read_text()) == json.loads(json.dumps(summary))
    assert set(summary["methods"]) == set(recipe.METHODS)
    m = summary["methods"]
    dataset = BehaviourDataset.load(out / "cce" / "dataset")
    assert m["Off-Pol-CCE"]["samples"] == len(dataset) == 4 * 50
    assert m["CAC"]["samples"] == 400 * 2 * 2  # steps per copy x 2 simulations x R replicas
    assert m["CAC"]["steps_per_copy"] == 400
    for name in ("MDPT", "MDPT_MinConstr", "MDPT_MaxConstr"):
        assert m[name]["samples"] is None
    # alpha = 100 never binds: the LP optimum is the unconstrained one (MDPT)
    assert summary["alpha"] == 100.0 and not summary["constraint_binds"]
    assert summary["lp"]["value"] == pytest.approx(m["MDPT"]["exact_value"], abs=1e-6)

    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["step", "method", "value_mean", "value_se", "constraint_mean", "constraint_se"]
    for name in recipe.METHODS:
        steps = [int(r["step"]) for r in rows if r["method"] == name]
        assert steps == list(range(1, 101))


def test_numbers_match_exact_evaluation(tiny_run):
    out, summary = tiny_run
    env = envs.make("random_mdp", initial_state=0, alpha=[100.0])
    model = env.model.to(dtype=torch.float64)
    m = summary["methods"]
    # the saved learned policies give the reported exact numbers
    for name, path in (("Off-Pol-CCE", "cce/final_policy.pt"), ("CAC", "cac/final_policy.pt")):
        ev = evaluate_policy(model, torch.load(out / path)["probs"].double())
        assert float(ev["value"]) == pytest.approx(m[name]["exact_value"], abs=1e-5)
        assert float(ev["constraint"][0]) == pytest.approx(m[name]["exact_constraint"][0], abs=1e-5)
    # MDPT minimises the cost-to-go: no method's exact V is lower; MinConstr/MaxConstr bound every G
    for name in recipe.METHODS:
        assert m["MDPT"]["exact_value"] <= m[name]["exact_value"] + 1e-9
        assert m["MDPT_MinConstr"]["exact_constraint"][0] <= m[name]["exact_constraint"][0] + 1e-9
        assert m[name]["exact_constraint"][0] <= m["MDPT_MaxConstr"]["exact_constraint"][0] + 1e-9
    # the 100-step Monte Carlo curves end near the exact (infinite-horizon) values: truncation
    # costs at most gamma^100 max|signal| / (1 - gamma) < 3e-4
    tail = 0.9**100 * 10
    for name in recipe.METHODS:
        r = m[name]
        assert abs(r["mc_value"] - r["exact_value"]) <= 4.5 * r["mc_value_se"] + tail, name
        assert abs(r["mc_constraint"][0] - r["exact_constraint"][0]) <= 4.5 * r["mc_constraint_se"][0] + tail, name
    # the extremes are far apart relative to the Monte Carlo noise (the test can fail)
    gap = m["MDPT_MaxConstr"]["mc_constraint"][0] - m["MDPT_MinConstr"]["mc_constraint"][0]
    assert gap > 10 * (m["MDPT_MaxConstr"]["mc_constraint_se"][0] + m["MDPT_MinConstr"]["mc_constraint_se"][0])


def test_cac_resume_equals_uninterrupted(tiny_run, tmp_path):
    out_full, _ = tiny_run
    out = tmp_path / "resumed"
    first = recipe.main([*TINY, "--cac-steps", "200", "--out", str(out)])
    assert first["methods"]["CAC"]["steps_per_copy"] == 200
    with pytest.raises(FileExistsError):
        recipe.main([*TINY, "--cac-steps", "400", "--out", str(out)])
    with pytest.raises(ValueError, match=r"different configuration than the checkpoint: env_kwargs.horizon: checkpoint 20 -> now 7"):
        recipe.main([*TINY, "--cac-steps", "400", "--cac-horizon", "7", "--resume", "--out", str(out)])
    second = recipe.main([*TINY, "--cac-steps", "400", "--resume", "--out", str(out)])
    assert second["methods"]["CAC"]["samples"] == 400 * 2 * 2
    full = torch.load(out_full / "cac" / "final_policy.pt")["replica_probs"]
    resumed = torch.load(out / "cac" / "final_policy.pt")["replica_probs"]
    assert torch.equal(full, resumed)
    assert second["methods"]["CAC"]["exact_value"] == pytest.approx(
        json.loads((out_full / "summary.json").read_text())["methods"]["CAC"]["exact_value"], abs=1e-12)


def test_cac_is_the_one_pipeline(tiny_run, tmp_path):
    """Fig. 8's CAC is run_finite_cac at the figure's settings: the same summary numbers and policy file."""
    from safe_cce.pipelines.finite_cac import run_finite_cac

    out_full, summary = tiny_run
    args = recipe.build_parser().parse_args([*TINY, "--cac-steps", "400", "--out", str(tmp_path)])
    direct = run_finite_cac(recipe.cac_config(args), tmp_path / "cac")
    cac = summary["methods"]["CAC"]
    assert cac["exact_value"] == direct["final_exact_value"] and cac["samples"] == direct["env_steps"]
    assert cac["replica_exact_value"] == direct["replica_exact_values"]
    fig, own = (torch.load(p / "final_policy.pt") for p in (out_full / "cac", tmp_path / "cac"))
    assert torch.equal(fig["probs"], own["probs"]) and torch.equal(fig["replica_probs"], own["replica_probs"])
    # the learned policy is the state-wise mean of the replicas' tables (two replicas here)
    assert own["replica_probs"].shape[0] == 2
    assert torch.allclose(own["probs"], own["replica_probs"].double().mean(0).float(), atol=1e-6)
