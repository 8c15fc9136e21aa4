"""Full-model baselines (MDPT, MDPT_MinConstr, MDPT_MaxConstr, LP) against the exact LP."""
from __future__ import annotations

import math

import pytest
import torch

from safe_cce.cmdp.model import CMDPModel
from safe_cce_envs.random_mdp import random_mdp_model
from safe_cce.baselines.full_model import BASELINE_NAMES, full_model_baselines
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.cmdp.solvers import solve_cmdp_lp


def _maximising_model(S: int = 9, A: int = 3, seed: int = 3) -> CMDPModel:
    g = torch.Generator().manual_seed(seed)
    P = torch.rand(S, A, S, generator=g, dtype=torch.float64) ** 2
    P = P / P.sum(-1, keepdim=True)
    R = torch.randn(S, A, generator=g, dtype=torch.float64)
    C = torch.randn(S, A, 1, generator=g, dtype=torch.float64)
    return CMDPModel(P, R, C, torch.full((S,), 1.0 / S, dtype=torch.float64), 0.85)


def _cost_extreme_lp(model: CMDPModel, k: int = 0, *, minimise: bool = True) -> float:
    """min (or max) over all policies of G_k, from the LP on a model whose reward is -c_k (or c_k)."""
    sign = -1.0 if minimise else 1.0
    m = CMDPModel(model.transition, sign * model.cost[..., k], model.cost, model.initial, model.gamma, maximize=True)
    lp = solve_cmdp_lp(m, None)
    assert lp.feasible
    return sign * lp.value


def _random_policies(S: int, A: int, n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    soft = torch.softmax(3 * torch.randn(n, S, A, generator=g, dtype=torch.float64), -1)
    det = torch.nn.functional.one_hot(torch.randint(A, (n, S), generator=g), A).double()
    return torch.cat([soft, det])


@pytest.mark.parametrize("model", [random_mdp_model(12, 3, seed=5, dtype=torch.float64), _maximising_model()],
                         ids=["minimise", "maximise"])
def test_baselines_against_lp(model):
    S, A = model.num_states, model.num_actions
    b = full_model_baselines(model, None)
    assert set(b) == set(BASELINE_NAMES)
    for name in BASELINE_NAMES:
        assert b[name]["policy"].shape == (S, A)
        assert torch.allclose(b[name]["policy"].sum(-1), torch.ones(S, dtype=torch.float64))
        ev = evaluate_policy(model, b[name]["policy"])
        assert b[name]["value"] == pytest.approx(float(ev["value"]), abs=1e-9)
        assert torch.allclose(b[name]["constraint"], ev["constraint"], atol=1e-9)

    # MDPT is the unconstrained optimum in the model's own direction: equals the LP without constraints
    assert b["MDPT"]["value"] == pytest.approx(b["LP"]["lp_value"], abs=1e-7)
    assert b["LP"]["value"] == pytest.approx(b["LP"]["lp_value"], abs=1e-7)

    # MinConstr / MaxConstr attain the LP's min / max over all policies of G
    g_min, g_max = _cost_extreme_lp(model, minimise=True), _cost_extreme_lp(model, minimise=False)
    assert b["MDPT_MinConstr"]["constraint"][0].item() == pytest.approx(g_min, abs=1e-7)
    assert b["MDPT_MaxConstr"]["constraint"][0].item() == pytest.approx(g_max, abs=1e-7)
    # and bound every other policy's G; MDPT's V bounds every policy's V
    pols = _random_policies(S, A, 64)
    ev = evaluate_policy(model, pols)
    G = ev["constraint"][:, 0]
    assert (G >= g_min - 1e-9).all() and (G <= g_max + 1e-9).all()
    assert G.max() < g_max - 1e-6 or G.min() > g_min + 1e-6  # the sample does not trivially hit both ends
    sign = 1.0 if model.maximize else -1.0
    assert (sign * ev["value"] <= sign * b["MDPT"]["value"] + 1e-9).all()


def test_binding_threshold_lies_between_the_extremes():
    model = random_mdp_model(12, 3, seed=5, dtype=torch.float64)  # minimise the cost-to-go
    free = full_model_baselines(model, None)
    g_min = free["MDPT_MinConstr"]["constraint"][0].item()
    g_unc = free["MDPT"]["constraint"][0].item()
    assert g_unc > g_min + 0.1  # the unconstrained optimum is not the cheapest in G: a threshold can bind
    alpha = 0.5 * (g_min + g_unc)
    b = full_model_baselines(model, [alpha])
    lp = b["LP"]
    assert lp["feasible"] and lp["status"] == "optimal"
    G = lp["constraint"][0].item()
    assert G == pytest.approx(alpha, abs=1e-6)  # binds
    assert b["MDPT_MinConstr"]["constraint"][0].item() <= G <= b["MDPT_MaxConstr"]["constraint"][0].item()
    assert lp["value"] > b["MDPT"]["value"] + 1e-6  # a minimised objective pays for the constraint
    # the constraint-free baselines do not depend on alpha
    for name in ("MDPT", "MDPT_MinConstr", "MDPT_MaxConstr"):
        assert torch.equal(b[name]["policy"], free[name]["policy"])


def test_infeasible_lp_and_bad_index():
    model = random_mdp_model(6, 2, seed=0, dtype=torch.float64)
    b = full_model_baselines(model, [-100.0])
    assert not b["LP"]["feasible"] and b["LP"]["policy"] is None and math.isnan(b["LP"]["value"])
    assert b["MDPT"]["policy"] is not None
    with pytest.raises(ValueError, match="constraint"):
        full_model_baselines(model, None, constraint=1)
