"""Sweeps (safe_cce.sweep): the grid, skip/resume/failure of trials, Ray = local, results over seeds."""
from __future__ import annotations

import csv
import itertools
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

import safe_cce_envs as envs
from safe_cce.pipelines import config as finite_config, empirical_lp, finite_cce
from safe_cce.cli import main as cli_main
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.sweep import SweepSpec, expand, method_names, run_sweep
from safe_cce.sweep import methods as M
from safe_cce.sweep.cli import main as sweep_main
from safe_cce.sweep.engine import score
from safe_cce.sweep.spec import FINITE

pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py

# tiny runs: an 6-state random MDP (cost-to-go, minimised), a few CE iterations on 2 x 100 transitions
TINY = {"iterations": 3, "samples": 12, "data_steps": 100, "data_envs": 2, "bootstrap": 0,
        "steps_per_iteration": 40, "env.num_states": 6, "env.num_actions": 2}
TIME_KEYS = {"wall_mean", "wall_std", "trial_seconds_mean"}


def _csv(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def _numbers(path: Path) -> list[dict]:
    """results.csv without its time columns."""
    return [{k: v for k, v in r.items() if k not in TIME_KEYS} for r in _csv(path)]


# ----------------------------------------------------------------------------- the grid
def test_methods_follow_the_evaluators(monkeypatch):
    assert method_names() == (*(f"cce-{e}" for e in finite_config.EVALUATORS), "cac", "empirical-lp")
    monkeypatch.setattr(finite_config, "EVALUATORS", (*finite_config.EVALUATORS, "brand-new"))
    assert "cce-brand-new" in method_names()
    config = M.build_config("cce-brand-new", "random_mdp", seed=3, threshold=[1.5])
    assert (config.evaluator, config.seed, config.env_kwargs["alpha"]) == ("brand-new", 3, [1.5])


def test_expand_counts_axes_and_collapses_fields_a_method_lacks():
    spec = SweepSpec(["random_mdp", "threshold_mdp"], ["cce-ptd", "cac"], seeds=[0, 1, 2],
                     thresholds={"random_mdp": [0, 1], "threshold_mdp": [2]}, config={"iterations": 7},
                     method_config={"cac": {"iterations": 9}}, grid={"samples": [20, 30], "env.gamma": [0.8]})
    trials = expand(spec)
    # random_mdp: cce 2 thr x 2 samples x 3 seeds + cac 2 x 3; threshold_mdp: half the thresholds
    assert len(trials) == (12 + 6) + (6 + 3)
    assert len({t.key for t in trials}) == len(trials)
    cce = [t for t in trials if t.method == "cce-ptd"]
    assert {t.config["samples"] for t in cce} == {20, 30} and {t.config["iterations"] for t in cce} == {7}
    assert {t.config["evaluator"] for t in cce} == {"ptd"}
    cac = [t for t in trials if t.method == "cac"]
    assert {t.config["iterations"] for t in cac} == {9} and "samples" not in cac[0].config
    assert all(t.config["env_kwargs"]["gamma"] == 0.8 for t in trials)
    assert {tuple(t.config["env_kwargs"]["alpha"]) for t in trials if t.benchmark == "threshold_mdp"} == {(2.0,)}
    assert trials[0].key == "random_mdp/cce-ptd/alpha=0/samples=20/env.gamma=0.8/seed=0"
    per = expand(SweepSpec(["random_mdp", "chain_walk"], {"random_mdp": ["cac"], "chain_walk": ["cce-etd", "cac"]}))
    assert [(t.benchmark, t.method) for t in per] == [("random_mdp", "cac"), ("chain_walk", "cce-etd"),
                                                      ("chain_walk", "cac")]
    # no threshold given: the recipe's alpha and settings (safe_cce/figures/threshold_mdp.py), for ETD/PTD its TD ones
    from safe_cce.figures import threshold_mdp as recipe

    tab, etd = expand(SweepSpec(["threshold_mdp"], ["cce-tabular", "cce-etd"]))
    assert tab.config["env_kwargs"]["alpha"] == recipe.DEFAULTS["alpha"] == tab.labels()["threshold"]
    assert (tab.config["confidence"], tab.config["weighting"]) == (recipe.DEFAULTS["confidence"], "rank")
    assert etd.config["margin"] == recipe.TD_MARGIN and etd.config["confidence"] is None
    assert etd.config["weighting"] == recipe.TD_SETTINGS["weighting"] != "rank"


@pytest.mark.parametrize("spec, words", [
    (dict(benchmarks=["vehicle"], methods=["cac"]), "non-finite"),
    (dict(benchmarks=["random_mdp"], methods=["cce-nope"]), "unknown method"),
    (dict(benchmarks=["random_mdp"], methods=["cac"], config={"sampels": 3}), "no method's config has a field"),
    (dict(benchmarks=["random_mdp"], methods=["cac"], grid={"iterations": 3}), "non-empty list"),
    (dict(benchmarks=["random_mdp"], methods=["cac"], thresholds={"chain_walk": [1]}), "not among the benchmarks"),
    (dict(benchmarks=["random_mdp"], methods=[]), "at least one"),
    (dict(benchmarks=["random_mdp"], methods={"chain_walk": ["cac"]}), "methods per benchmark"),
])
def test_bad_specs_get_one_line_errors(spec, words):
    with pytest.raises(ValueError, match=words):
        expand(SweepSpec(**spec))


def test_empirical_lp_runs_run_empirical_lp_and_says_so_when_missing(tmp_path, monkeypatch):
    spec = SweepSpec(["random_mdp"], ["empirical-lp", "cce-tabular"], seeds=[3], thresholds=[0.5], config=TINY)
    records = run_sweep(spec, tmp_path / "sweep")["records"]
    assert [r["status"] for r in records] == ["done", "done"]
    direct = empirical_lp.run_empirical_lp(finite_config.FiniteCCEConfig(**expand(spec)[0].config), tmp_path / "direct")
    assert (records[0]["value"], records[0]["ratio"]) == (direct["final_exact_value"], direct["fraction_of_lp_optimum"])
    assert direct["seed"] == 3 and direct["config"]["data_steps"] == TINY["data_steps"]
    monkeypatch.delattr(empirical_lp, "run_empirical_lp")
    with pytest.raises(M.MethodUnavailable, match="not available in this version"):
        expand(SweepSpec(["random_mdp"], ["empirical-lp"]))


# ----------------------------------------------------------------------------- scores and results
def test_ratio_of_a_summary_without_one_against_every_deterministic_policy(tmp_path):
    """CAC's summary has no V/V*: the sweep scores its final_policy.pt. At a threshold that never
    binds, V* and V_worst are the smallest and largest cost-to-go of the A^S deterministic policies."""
    env = envs.make("random_mdp", num_states=4, num_actions=2, alpha=[100.0])
    model = env.model.to(dtype=torch.float64)
    assert not model.maximize
    tables = [torch.eye(2, dtype=torch.float64)[list(a)] for a in itertools.product(range(2), repeat=4)]
    values = [float(evaluate_policy(model, t)["value"]) for t in tables]
    for i in (int(np.argmin(values)), int(np.argmax(values)), 5):
        torch.save({"probs": tables[i].float()}, tmp_path / "final_policy.pt")
        summary = {"final_exact_value": values[i], "final_exact_constraint": [0.0], "final_feasible": True,
                   "wall_seconds": 1.0, "thresholds": [100.0], "maximize": False, "env": env.config}
        s = score(summary, tmp_path)
        assert s["worst_value"] == pytest.approx(max(values), abs=1e-8)
        assert s["lp_value"] == pytest.approx(min(values), abs=1e-6)
        assert s["ratio"] == pytest.approx((max(values) - values[i]) / (max(values) - min(values)), abs=1e-6)


def test_local_sweep_equals_direct_runs_and_aggregates_over_seeds(tmp_path):
    spec = SweepSpec(["random_mdp"], ["cce-etd-lstd", "cce-exact"], seeds=[0, 1, 2], thresholds=[0.5], config=TINY)
    out = run_sweep(spec, tmp_path / "sweep")
    assert [r["status"] for r in out["records"]] == ["done"] * 6
    # trial 0 is exactly the pipeline run with the same config
    t0 = expand(spec)[0]
    direct = finite_cce.run_finite_cce(finite_config.FiniteCCEConfig(**t0.config), tmp_path / "direct")
    mine = json.loads((tmp_path / "sweep" / "trials" / t0.key / "summary.json").read_text())
    assert mine["final_exact_value"] == direct["final_exact_value"] and mine["config"]["evaluator"] == "etd-lstd"
    # results.csv: mean / std (ddof 1) / worst over the seeds' summaries
    rows = {r["method"]: r for r in _csv(tmp_path / "sweep" / "results.csv")}
    for method in ("cce-etd-lstd", "cce-exact"):
        summaries = [json.loads((tmp_path / "sweep" / "trials" / "random_mdp" / method / "alpha=0.5" / f"seed={s}"
                                 / "summary.json").read_text()) for s in range(3)]
        v = np.array([s["final_exact_value"] for s in summaries])
        g = np.array([s["final_exact_constraint"][0] for s in summaries])
        row = rows[method]
        assert float(row["V_mean"]) == pytest.approx(v.mean()) and float(row["V_std"]) == pytest.approx(v.std(ddof=1))
        assert float(row["G_worst"]) == pytest.approx(g.max())
        assert float(row["feasible_fraction"]) == pytest.approx(np.mean([s["final_feasible"] for s in summaries]))
        assert int(row["seeds"]) == 3 and float(row["threshold"]) == 0.5
    md = (tmp_path / "sweep" / "results.md").read_text()
    assert "| random_mdp | cce-exact | 0.5 | 3 |" in md
    assert (tmp_path / "sweep" / "random_mdp_vs_threshold.png").stat().st_size > 1000


# ----------------------------------------------------------------------------- failure, resume, Ray
def test_a_failing_trial_is_recorded_and_the_others_finish(tmp_path, monkeypatch):
    # a setting out of its range is refused before any trial (tests/cli/test_trust.py); here the
    # trials of samples = 16 fail inside the run, those of samples = 12 finish
    real = finite_cce.run_finite_cce

    def fail_at_16(config, out, **kw):
        if config.samples == 16:
            raise ValueError("samples 16 fails in this test's stand-in run")
        return real(config, out, **kw)

    monkeypatch.setattr(finite_cce, "run_finite_cce", fail_at_16)
    spec = SweepSpec(["random_mdp"], ["cce-exact"], seeds=[0, 1], config=TINY, grid={"samples": [12, 16]})
    records = run_sweep(spec, tmp_path)["records"]
    assert [(r["samples"], r["status"]) for r in records] == [(12, "done"), (12, "done"), (16, "failed"), (16, "failed")]
    bad = records[2]
    assert "samples 16 fails" in bad["error"] and "\n" not in bad["error"]
    folder = tmp_path / "trials" / bad["key"]
    assert "Traceback" in (folder / "error.txt").read_text() and not (folder / "summary.json").exists()
    rows = {int(r["samples"]): r for r in _csv(tmp_path / "results.csv")}
    assert (rows[16]["seeds"], rows[16]["failed"], rows[16]["failed_seeds"]) == ("0", "2", "0 1")
    assert rows[12]["seeds"] == "2" and rows[12]["failed"] == "0"
    md = (tmp_path / "results.md").read_text()
    assert "## Failed trials" in md and f"`{bad['key']}`: ValueError: samples 16 fails" in md
    # run again: the finished ones are skipped, the failed ones retried (and fail again)
    again = run_sweep(spec, tmp_path)["records"]
    assert [r["status"] for r in again] == ["skipped", "skipped", "failed", "failed"]


def test_an_interrupted_sweep_resumes_without_rerunning_finished_trials(tmp_path, monkeypatch):
    spec = SweepSpec(["random_mdp"], ["cce-etd-lstd"], seeds=[0, 1, 2, 3], config={**TINY, "iterations": 4})
    real = finite_cce.run_finite_cce
    calls = []

    def stop_third_trial_at_iteration_2(config, out, **kw):
        calls.append(Path(out).name)

        def stop(row):
            if row["iteration"] == 2:
                raise KeyboardInterrupt  # as Ctrl-C would, after iteration 2's checkpoint

        return real(config, out, on_iteration=stop if len(calls) == 3 else None, **kw)

    monkeypatch.setattr(finite_cce, "run_finite_cce", stop_third_trial_at_iteration_2)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, tmp_path)
    monkeypatch.setattr(finite_cce, "run_finite_cce", real)
    trials = [tmp_path / "trials" / t.key for t in expand(spec)]
    assert [(d / "summary.json").exists() for d in trials] == [True, True, False, False]
    assert (trials[2] / "checkpoint.pt").exists() and not trials[3].exists()
    stamps = [(d / "summary.json").stat().st_mtime_ns for d in trials[:2]]
    records = run_sweep(spec, tmp_path)["records"]
    assert [r["status"] for r in records] == ["skipped", "skipped", "done", "done"]
    assert [(d / "summary.json").stat().st_mtime_ns for d in trials[:2]] == stamps
    assert records[2]["resumed_from"] == 2 and records[3]["resumed_from"] == 0
    # the resumed trial continued exactly: the same metrics as an uninterrupted run
    uninterrupted = tmp_path / "direct"
    real(finite_config.FiniteCCEConfig(**expand(spec)[2].config), uninterrupted)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_seconds"} for r in rows]  # noqa: E731
    assert strip(_csv(trials[2] / "metrics.csv")) == strip(_csv(uninterrupted / "metrics.csv"))


def test_ray_on_two_cpus_gives_exactly_the_local_numbers(tmp_path):
    pytest.importorskip("ray")
    spec = SweepSpec(["random_mdp"], ["cce-etd-lstd", "cac"], seeds=[0, 1], thresholds=[0.5], config=TINY)
    local = run_sweep(spec, tmp_path / "local", engine="local")
    remote = run_sweep(spec, tmp_path / "ray", engine="ray", num_cpus=2)
    assert [r["status"] for r in remote["records"]] == ["done"] * 4
    assert {r["pid"] for r in remote["records"]}.isdisjoint({os.getpid()})  # ran in Ray's workers
    assert {r["torch_threads"] for r in remote["records"]} == {1}
    assert _numbers(tmp_path / "ray" / "results.csv") == _numbers(tmp_path / "local" / "results.csv")
    for a, b in zip(local["records"], remote["records"]):
        assert (a["key"], a["value"], a["constraint"]) == (b["key"], b["value"], b["constraint"])


# ----------------------------------------------------------------------------- command line
def test_command_line_flags_spec_file_and_errors(tmp_path, capsys):
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"benchmarks": ["random_mdp"], "methods": ["cce-exact"], "seeds": [0, 1],
                                "config": TINY}))
    argv = ["sweep", "--spec", str(spec), "--seeds", "1", "--thresholds", "random_mdp=0.5,1", "--out",
            str(tmp_path / "s"), "--no-progress"]
    assert cli_main(argv) == 0
    printed = capsys.readouterr().out
    assert "2 run, 0 already finished, 0 failed" in printed and "| random_mdp | cce-exact | 1 | 1 |" in printed
    assert sorted(p.name for p in (tmp_path / "s" / "trials" / "random_mdp" / "cce-exact").iterdir()) == [
        "alpha=0.5", "alpha=1"]
    assert cli_main(argv) == 0 and "0 run, 2 already finished" in capsys.readouterr().out
    assert cli_main([*argv, "--set", "iterations=4"]) == 1  # other settings into the same folders: refused, loudly
    captured = capsys.readouterr()
    assert "0 run, 0 already finished, 2 failed" in captured.out
    assert "holds a trial with other settings (['iterations'])" in captured.out
    assert captured.err.startswith("safe-cce: error: 2 of 2 trial(s) failed") and captured.err.count("\n") == 1
    assert sweep_main(["--benchmarks", "random_mdp", "--methods", "cce-bogus", "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("safe-cce sweep: error: unknown method 'cce-bogus'") and "\n" not in err
    assert sweep_main(["--spec", str(tmp_path / "none.json"), "--out", str(tmp_path / "x")]) == 1
    assert "no sweep spec at" in capsys.readouterr().err


def test_help_lists_the_methods_and_defaults(capsys):
    assert sweep_main(["--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: python -m safe_cce.sweep") and "--engine {local,ray}" in out
    assert "(default: local)" in out and all(m in out for m in method_names() if m.startswith("cce-"))
    assert cli_main(["sweep", "--help"]) == 0 and capsys.readouterr().out.startswith("usage: safe-cce sweep")


def test_the_paper_grid_uses_each_recipes_threshold():
    from safe_cce.sweep.paper import paper_spec

    trials = expand(paper_spec([0, 1], quick=True))
    assert len(trials) == (2 + 4 + 5) * 2  # chain walk: CCE, LP; threshold MDP: + ETD, PTD; random MDP: + CAC
    alphas = {t.benchmark: t.config["env_kwargs"]["alpha"] for t in trials}
    # each figure recipe's threshold (safe_cce/figures/<benchmark>.py DEFAULTS)
    import importlib

    assert alphas == {b: importlib.import_module(f"safe_cce.figures.{b}").DEFAULTS["alpha"] for b in FINITE}
    assert {t.config["iterations"] for t in trials} == {2}


def test_reproduce_seeds_adds_the_table_over_seeds(tmp_path, monkeypatch, capsys):
    from safe_cce.sweep import paper

    monkeypatch.setattr(paper, "FINITE", ("random_mdp",))  # one small benchmark keeps it quick
    monkeypatch.setitem(paper.QUICK, "env.num_states", 10)
    out = tmp_path / "paper"
    assert cli_main(["reproduce", "--out", str(out), "--quick", "--only", "solve_benchmarks", "--seeds", "0", "1"]) == 0
    rows = _csv(out / "seeds" / "results.csv")
    assert {(r["benchmark"], r["seeds"]) for r in rows} == {("random_mdp", "2")} and len(rows) == 5
    report = (out / "report.md").read_text()
    from safe_cce.figures.random_mdp import DEFAULTS

    alpha = DEFAULTS["alpha"][0]
    assert "## Over seeds 0, 1 (`seeds/`, 10 trials" in report and f"| random_mdp | cac | {alpha:g} | 2 |" in report
