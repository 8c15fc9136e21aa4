"""Learning quality of Off-Pol-CCE, checked by exact evaluation against the LP optimum.

The default suite runs a reduced threshold-MDP setting (the recipe's defaults, fewer
iterations); the full settings of the recipes are marked slow (``make test-slow``).
"""
from __future__ import annotations

import pytest

from recipes.chain_walk import DEFAULTS as CHAIN_DEFAULTS
from recipes.threshold_mdp import DEFAULTS as THRESHOLD_DEFAULTS
from safe_cce.experiment import FiniteCCEConfig, run_finite_cce


def _config(benchmark: str, defaults: dict, **kw) -> FiniteCCEConfig:
    d = dict(defaults)
    env_kwargs = {"alpha": d.pop("alpha")}
    if "gamma" in d:
        env_kwargs["gamma"] = d.pop("gamma")
    d.update(kw)
    return FiniteCCEConfig(benchmark=benchmark, env_kwargs=env_kwargs, **d)


def test_threshold_mdp_reduced_run_is_feasible_and_near_the_lp(tmp_path):
    s = run_finite_cce(_config("threshold_mdp", THRESHOLD_DEFAULTS, iterations=20), tmp_path)
    assert s["lp_value"] == pytest.approx(50.0)
    # feasible under EXACT evaluation, although CEM only ever saw off-policy estimates
    assert s["final_feasible"], s["final_exact_constraint"]
    # the paper's reported policy reaches 37 (74% of the optimum); 20 iterations reach > 92%
    assert s["final_exact_value"] > 0.92 * s["lp_value"], s["final_exact_value"]


@pytest.mark.slow
def test_threshold_mdp_full_run_within_5_percent(tmp_path):
    s = run_finite_cce(_config("threshold_mdp", THRESHOLD_DEFAULTS), tmp_path)
    assert s["final_feasible"]
    assert s["final_exact_value"] >= 0.95 * s["lp_value"], s["final_exact_value"]


@pytest.fixture(scope="module")
def chain_walk_run(tmp_path_factory):
    return run_finite_cce(_config("chain_walk", CHAIN_DEFAULTS), tmp_path_factory.mktemp("chain"))


@pytest.mark.slow
def test_chain_walk_full_run_is_feasible_and_improves(chain_walk_run):
    s = chain_walk_run
    assert s["final_feasible"]
    # the uniform start policy has exact V ~ -10 and G ~ 10.5 > alpha; measured: V = 7.8, G = 7.6
    assert s["final_exact_value"] > 0.0, s["final_exact_value"]


@pytest.mark.slow
@pytest.mark.xfail(reason="open: 60 iterations reach V = 7.8 of the LP optimum 32.2 (issue 4)", strict=False)
def test_chain_walk_full_run_within_5_percent(chain_walk_run):
    assert chain_walk_run["final_exact_value"] >= 0.95 * chain_walk_run["lp_value"]
