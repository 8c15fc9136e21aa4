"""The `safe-cce` command line: every subcommand on small settings, in-process through main()."""
from __future__ import annotations

import csv
import importlib.machinery
import json
import subprocess
import sys
import types
from pathlib import Path

import pytest
import torch

import safe_cce_envs as envs
from safe_cce import cli, reproduce
from safe_cce.cli import main, run

SMALL = ["--samples", "12", "--data-steps", "300", "--data-envs", "1", "--no-progress"]


pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return [{k: v for k, v in r.items() if k != "wall_seconds"} for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def cce_run(tmp_path_factory):
    """One small CCE run on the threshold MDP shared by the evaluate tests."""
    out = tmp_path_factory.mktemp("cli") / "thr"
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert main(["train", "cce", "threshold_mdp", "--out", str(out), "--iterations", "3", *SMALL]) == 0
    finally:
        torch.set_num_threads(n)
    return out


# ----------------------------------------------------------------------------- help
def test_help_in_a_real_subprocess():
    script = Path(sys.executable).parent / "safe-cce"
    cmds = [[sys.executable, "-m", "safe_cce", "--help"]]
    if script.exists():  # the console script of `pip install -e .`
        cmds.append([str(script), "--help"])
    for cmd in cmds:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, res.stderr
        for word in ("collect", "train", "evaluate", "solve", "reproduce", "examples:"):
            assert word in res.stdout


@pytest.mark.parametrize("argv", [["collect"], ["train"], ["train", "cce"], ["train", "cac"], ["evaluate"],
                                  ["solve"], ["reproduce"]])
def test_every_subcommand_has_help(argv, capsys):
    assert main([*argv, "--help"]) == 0
    assert f"usage: safe-cce {' '.join(argv)}" in capsys.readouterr().out


def test_static_benchmark_names_match_the_registry():
    assert tuple(sorted(envs.BENCHMARKS)) == cli.BENCHMARK_NAMES
    finite = tuple(sorted(n for n, c in envs.BENCHMARKS.items() if issubclass(c, envs.FiniteCMDPEnv)))
    assert finite == cli.FINITE_NAMES


def test_static_evaluator_names_match_the_pipeline():
    from safe_cce.pipelines.config import EVALUATORS

    assert cli.EVALUATORS == EVALUATORS


# ----------------------------------------------------------------------------- collect + train cce
def test_collect_then_train_equals_training_on_its_own_data(tmp_path, capsys):
    data = tmp_path / "data"
    assert main(["collect", "threshold_mdp", "--steps", "300", "--seed", "0", "--out", str(data), "--no-progress"]) == 0
    assert "collected 300 transitions" in capsys.readouterr().out
    assert (data / "safe_cce_dataset.json").is_file()
    # the collected folder is the dataset run_finite_cce would collect itself with the same settings
    a, b = tmp_path / "with_dataset", tmp_path / "own_data"
    assert main(["train", "cce", "threshold_mdp", "--dataset", str(data), "--out", str(a), "--iterations", "2", *SMALL]) == 0
    assert main(["train", "cce", "threshold_mdp", "--out", str(b), "--iterations", "2", *SMALL]) == 0
    assert _rows(a / "metrics.csv") == _rows(b / "metrics.csv")
    summary = json.loads((a / "summary.json").read_text())
    # the recipe's training defaults apply (safe_cce.pipelines.presets: a 99% bound); alpha and gamma are the env's
    assert summary["config"]["confidence"] == 0.99 and summary["config"]["env_kwargs"] == {}
    assert summary["thresholds"] == [0.0] and summary["env"]["gamma"] == 0.9
    assert summary["lp_value"] == pytest.approx(50.0)
    # collecting into a folder that holds a dataset needs --force
    assert main(["collect", "threshold_mdp", "--steps", "300", "--out", str(data)]) == 1
    assert "--force" in capsys.readouterr().err
    assert main(["collect", "threshold_mdp", "--steps", "200", "--out", str(data), "--force", "--no-progress"]) == 0


def test_train_resume_grows_iterations(tmp_path):
    out = tmp_path / "r"
    assert main(["train", "cce", "chain_walk", "--out", str(out), "--iterations", "1", *SMALL]) == 0
    assert main(["train", "cce", "chain_walk", "--out", str(out), "--iterations", "2", "--resume", *SMALL]) == 0
    assert [r["iteration"] for r in _rows(out / "metrics.csv")] == ["1", "2"]


def test_config_file_and_flags(tmp_path, cce_run):
    # a summary.json's config reruns the same settings; flags override it
    out = tmp_path / "again"
    summary = run(["train", "cce", "threshold_mdp", "--config", str(cce_run / "summary.json"), "--out", str(out),
                   "--iterations", "2", "--no-progress"])
    assert summary["config"]["samples"] == 12 and summary["iterations"] == 2
    assert _rows(out / "metrics.csv") == _rows(cce_run / "metrics.csv")[:2]


# ----------------------------------------------------------------------------- train cac
def test_train_cac_resumes_exactly_and_evaluates(tmp_path):
    base = ["train", "cac", "random_mdp", "--env-arg", "num_states=12", "--env-arg", "num_actions=3",
            "--steps-per-iteration", "100", "--actor-every", "20", "--no-progress"]
    full, part = tmp_path / "full", tmp_path / "part"
    assert main([*base, "--out", str(full), "--iterations", "3"]) == 0
    assert main([*base, "--out", str(part), "--iterations", "1"]) == 0
    assert main([*base, "--out", str(part), "--iterations", "3", "--resume"]) == 0
    assert _rows(full / "metrics.csv") == _rows(part / "metrics.csv")
    s = json.loads((full / "summary.json").read_text())
    assert s["algorithm"] == "cac" and s["env_steps"] == 3 * 100 * 2 and not s["maximize"]
    res = run(["evaluate", str(full / "final_policy.pt")])
    assert res["benchmark"] == "random_mdp" and res["value"] == pytest.approx(s["final_exact_value"], abs=1e-5)
    assert res["lp_value"] == pytest.approx(s["lp_value"])


def test_train_vehicle_points_to_its_recipe(tmp_path, capsys):
    assert main(["train", "cce", "vehicle", "--out", str(tmp_path / "v")]) == 1
    assert "python -m recipes.vehicle" in capsys.readouterr().err


# ----------------------------------------------------------------------------- evaluate
def test_evaluate_exact_and_monte_carlo(cce_run, capsys):
    summary = json.loads((cce_run / "summary.json").read_text())
    res = run(["evaluate", str(cce_run / "final_policy.pt"), "--monte-carlo", "--episodes", "32"])
    out = capsys.readouterr().out
    assert "exact:" in out and "LP optimum" in out and "Monte Carlo" in out
    assert json.loads(capsys.readouterr().out or "null") is None
    as_json = run(["evaluate", str(cce_run / "final_policy.pt"), "--json"])
    assert json.loads(capsys.readouterr().out)["value"] == pytest.approx(as_json["value"])  # only JSON
    assert res["value"] == pytest.approx(summary["final_exact_value"], abs=1e-4)
    assert res["lp_value"] == pytest.approx(50.0) and res["unconstrained_value"] == pytest.approx(100.0)
    mc = res["monte_carlo"]
    # 32 paths until gamma^t < 1e-6: within 4 standard errors of the exact value
    assert abs(mc["value"] - res["value"]) < 4 * mc["value_sem"] + 1e-3
    assert abs(mc["constraint"][0] - res["constraint"][0]) < 4 * mc["constraint_sem"][0] + 1e-3
    # a bare [S, A] tensor needs --benchmark
    bare = cce_run.parent / "bare.pt"
    torch.save(torch.full((400, 4), 0.25), bare)
    res = run(["evaluate", str(bare), "--benchmark", "threshold_mdp"])
    assert res["feasible"] is (res["constraint"][0] <= 0)


def test_evaluate_vehicle_actor_by_monte_carlo(tmp_path):
    from safe_cce.modules.policies import NeuralPopulation

    net = torch.nn.Sequential(torch.nn.Linear(6, 8), torch.nn.Tanh(), torch.nn.Linear(8, 130))
    pop = NeuralPopulation(net, num_actions=130)
    path = tmp_path / "vehicle_policy.pt"
    torch.save({"actor": pop.actor(pop.initial_theta()), "config": {"benchmark": "vehicle", "env_kwargs": {}}}, path)
    res = run(["evaluate", str(path), "--episodes", "4", "--steps", "10"])
    mc = res["monte_carlo"]
    assert mc["episodes"] == 4 and mc["steps"] == 10 and len(mc["constraint"]) == 1
    assert torch.isfinite(torch.tensor([mc["value"], *mc["constraint"]])).all()


# ----------------------------------------------------------------------------- solve
def test_solve(tmp_path, capsys):
    res = run(["solve", "threshold_mdp", "--out", str(tmp_path)])
    assert res["constrained"]["value"] == pytest.approx(50.0) and res["unconstrained"]["value"] == pytest.approx(100.0)
    assert res["constraint_binds"]
    assert json.loads((tmp_path / "optimum_threshold_mdp.json").read_text())["constrained"]["status"] == "optimal"
    capsys.readouterr()
    loose = run(["solve", "threshold_mdp", "--alpha", "100", "--json"])
    assert loose["constrained"]["value"] == pytest.approx(100.0) and not loose["constraint_binds"]
    assert json.loads(capsys.readouterr().out)["constrained"]["status"] == "optimal"  # --json prints only JSON
    assert main(["solve", "vehicle"]) == 1
    assert "needs a finite benchmark" in capsys.readouterr().err


# ----------------------------------------------------------------------------- reproduce
def test_reproduce_quick_tolerates_missing_and_failing_recipes(tmp_path, monkeypatch):
    broken = types.ModuleType("safe_cce.figures.broken_for_test")
    broken.__spec__ = importlib.machinery.ModuleSpec("safe_cce.figures.broken_for_test", None)

    def _fail(argv):
        raise RuntimeError("boom")

    broken.main = _fail
    monkeypatch.setitem(sys.modules, "safe_cce.figures.broken_for_test", broken)
    extra = [
        reproduce.Recipe("not_written_yet", ("Fig. 99",), "a recipe that does not exist", {"Fig. 99": "a claim"}, (),
                         None),
        reproduce.Recipe("broken_for_test", ("Fig. 98",), "a recipe that raises", {"Fig. 98": "another claim"}, (),
                         None),
    ]
    monkeypatch.setattr(reproduce, "RECIPES", [*reproduce.RECIPES, *extra])
    out = tmp_path / "rep"
    # a recipe that fails makes the whole command fail (exit 1), after the others ran and the report is written
    assert main(["reproduce", "--out", str(out), "--quick", "--only", "threshold_mdp", "not_written_yet",
                 "broken_for_test"]) == 1
    res = json.loads((out / "reproduce.json").read_text())
    assert res["failed"] == ["not_written_yet", "broken_for_test"]
    status = {k: v["status"] for k, v in res["recipes"].items()}
    assert res["recipes"]["threshold_mdp"]["detail"] == ""  # its summary read in the expected shape
    assert status == {"threshold_mdp": "ok", "not_written_yet": "missing", "broken_for_test": "failed"}
    report = (out / "report.md").read_text()
    assert "| Figure | Paper's claim | Our measurement | Status |" in report
    summary = json.loads((out / "threshold_mdp" / "summary.json").read_text())
    v = summary["main"]["final_exact_value"]
    for fig in ("Fig. 4", "Fig. 5", "Fig. 7"):
        assert f"| {fig} |" in report
    assert f"final V = {v:.4g}" in report  # our number, read from the recipe's summary.json
    assert "stays in states 100-199" in report  # beside the paper's claim
    assert "missing: module safe_cce.figures.not_written_yet does not exist yet" in report
    assert "failed: RuntimeError: boom" in report
    assert "](threshold_mdp/fig4_value_constraint.png)" in report
    assert (out / "threshold_mdp" / "fig4_value_constraint.png").is_file()
    assert main(["reproduce", "--out", str(out), "--only", "nope"]) == 2  # a usage error: not a recipe name


def test_reproduce_in_parallel_workers_gives_the_serial_numbers(tmp_path):
    """--jobs 2 runs recipes in two spawned processes: the same measurements as one after another,
    the report in the registry's order, each recipe's output in its recipe.log."""
    names = ["solve_benchmarks", "threshold_mdp"]
    serial = reproduce.reproduce(tmp_path / "serial", quick=True, only=names)
    parallel = reproduce.reproduce(tmp_path / "parallel", quick=True, only=names, jobs=2)
    assert not serial["failed"] and not parallel["failed"]
    for name in names:
        assert parallel["recipes"][name]["measured"] == serial["recipes"][name]["measured"]
    assert list(parallel["recipes"]) == names
    assert "figures and summary in" in (tmp_path / "parallel" / "threshold_mdp" / "recipe.log").read_text()
    with pytest.raises(ValueError, match="jobs must be a positive int"):
        reproduce.reproduce(tmp_path / "bad", quick=True, only=names, jobs=0)


def test_fig8_report_row_is_readable():
    summary = {"alpha": 100.0, "note": "alpha = 100 does not bind", "methods": {
        "CAC": {"exact_value": 0.0325, "exact_constraint": [-0.016], "samples": 800000},
        "MDPT": {"exact_value": -1.0737, "exact_constraint": [0.2], "samples": None}}}
    row = reproduce._measure_random_mdp_comparison(summary, Path("."))["Fig. 8"]
    assert "CAC: V = 0.0325, G = [-0.016] (800000 samples)" in row
    assert "MDPT: V = -1.074, G = [0.2] (model)" in row
    assert "alpha = 100 does not bind" in row


def test_evaluate_a_vehicle_recipe_policy(tmp_path):
    ve = pytest.importorskip("safe_cce.vehicle.pipeline")
    for policy in ("controller", "network", None):  # None: a file from before the "policy" setting (the network)
        config = ve.VehicleConfig(mc_runs=2, eval_steps=5, policy=policy or "network")
        population = ve.make_policy(config, ve.make_vehicle_env(config, 1))
        theta = ve.initial_theta(config, population, None) if policy == "controller" else population.initial_theta()
        saved = config.to_dict()
        if policy is None:
            del saved["policy"]
        path = tmp_path / f"final_policy_{policy}.pt"
        torch.save({"theta": theta, "config": saved}, path)  # what recipes.vehicle writes
        res = run(["evaluate", str(path), "--episodes", "2", "--steps", "5"])
        direct = ve.monte_carlo(config, population.actor(theta), runs=2, steps=5)
        assert res["benchmark"] == "vehicle"
        assert res["monte_carlo"]["value"] == pytest.approx(float(direct["value_mean"]))
        assert res["monte_carlo"]["constraint"] == pytest.approx(direct["constraint_mean"].tolist())
