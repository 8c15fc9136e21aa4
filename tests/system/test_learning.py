"""Learning quality of Off-Pol-CCE, checked by exact evaluation against the LP optimum.

The default suite runs the threshold-MDP recipe at its defaults and the chain-walk recipe on a
60-cell chain of the same family (its own LP optimum); the full chain is marked slow
(``make test-slow``).
"""
from __future__ import annotations

import pytest

from safe_cce.figures.chain_walk import DEFAULTS as CHAIN_DEFAULTS
from safe_cce.figures.threshold_mdp import DEFAULTS as THRESHOLD_DEFAULTS
from safe_cce.pipelines.config import FiniteCCEConfig
from safe_cce.pipelines.finite_cce import run_finite_cce


def _config(benchmark: str, defaults: dict, **kw) -> FiniteCCEConfig:
    d = dict(defaults)
    env_kwargs = {"alpha": d.pop("alpha")}
    if "gamma" in d:
        env_kwargs["gamma"] = d.pop("gamma")
    d.update(kw)
    return FiniteCCEConfig(benchmark=benchmark, env_kwargs=env_kwargs, **d)


def test_threshold_mdp_recipe_defaults_reach_98_percent(tmp_path):
    s = run_finite_cce(_config("threshold_mdp", THRESHOLD_DEFAULTS), tmp_path)
    assert s["lp_value"] == pytest.approx(50.0)
    # feasible under EXACT evaluation, although CEM only ever saw off-policy estimates
    assert s["final_feasible"], s["final_exact_constraint"]
    # the paper's reported policy reaches 37 (74% of the optimum); measured: 99.3% (seed 0), 99.9% (seed 1)
    assert s["final_exact_value"] >= 0.98 * s["lp_value"], s["final_exact_value"]
    # the empirical-model LP on the same data: the threshold MDP is deterministic, so its model is exact
    assert s["empirical_lp"]["final_exact_value"] == pytest.approx(50.0, abs=1e-6)


# The recipe's settings on a 60-cell chain of the same family (its own LP optimum 175.49), with 10^5
# transitions, 100 samples and 50 iterations. Measured over seeds 0-4 (99% bound): 96.4 / 97.8 / 98.2 /
# 98.5 / 96.4% of the LP optimum, all feasible (at a 95% bound seed 2 ended at G = 8.009 > 8).
CHAIN_60 = dict(num_states=60, goal_state=39, penalty_state=19, cost_width=8.0)


def test_chain_walk_reduced_run_is_feasible_and_within_5_percent(tmp_path):
    cfg = _config("chain_walk", CHAIN_DEFAULTS, samples=100, iterations=50, data_envs=10_000)
    cfg.env_kwargs.update(CHAIN_60)
    s = run_finite_cce(cfg, tmp_path)
    assert s["lp_value"] == pytest.approx(175.485, abs=1e-2)
    assert s["final_feasible"], s["final_exact_constraint"]
    assert s["final_exact_value"] >= 0.95 * s["lp_value"], s["final_exact_value"]
    assert s["iterations_infeasible_after_first_feasible"] == 0
    # the search tested the certificate's bound on its part of the data at the level its policy is
    # first tested at on the held-out part: the uniform behaviour is far from feasible (G about 10.5),
    # so the search's policy is the only candidate, at 99%, then the ladder's path: 7 points, the rung at
    # width 1, 7 points, the rung at width 0.5 (certified only after it); the certified bound holds in truth
    est, cert = s["final_estimate"], s["certificate"]
    tested = [c for c in cert["candidates"] if c["candidate"] and "rung" not in c]
    assert [c["label"] for c in tested] == ["search"]
    rungs = [c for c in cert["candidates"] if "rung" in c]
    assert [c["label"] for c in rungs][7::8] == ["search at width 1", "search at width 0.5"] and len(rungs) == 16
    assert all(tested[0]["certified"] for c in rungs if c["certified"])
    assert est["bound"] == "certificate" and est["confidence"] == pytest.approx(0.99) and est["constraint_bound"][0] < 8.0
    assert cert["certified"] and cert["confidence"] == 0.99
    assert s["final_exact_constraint"][0] <= cert["constraint_bound"][0] < 8.0


@pytest.fixture(scope="module")
def chain_walk_run(tmp_path_factory):
    return run_finite_cce(_config("chain_walk", CHAIN_DEFAULTS), tmp_path_factory.mktemp("chain"))


@pytest.mark.slow
def test_chain_walk_full_run_within_5_percent(chain_walk_run):
    """The recipe's defaults on the paper's 450-cell chain (10^6 transitions, tabular evaluator, 99% bound)."""
    s = chain_walk_run
    assert s["final_feasible"], s["final_exact_constraint"]
    assert s["iterations_infeasible_after_first_feasible"] == 0
    assert s["final_exact_value"] >= 0.95 * s["lp_value"], s["final_exact_value"]


@pytest.mark.slow
def test_chain_walk_search_alone_reaches_5_percent_with_the_exact_evaluator(tmp_path):
    """The search with the model-based oracle in place of an estimator, at the settings measured in
    issue 4 (200 samples; 150 iterations V = 30.63, 95.1% of 32.19; 200: V = 30.85, 95.8%)."""
    s = run_finite_cce(_config("chain_walk", CHAIN_DEFAULTS, evaluator="exact", confidence=None, samples=200,
                               iterations=200), tmp_path)
    assert s["final_feasible"], s["final_exact_constraint"]
    assert s["final_exact_value"] >= 0.95 * s["lp_value"], s["final_exact_value"]
