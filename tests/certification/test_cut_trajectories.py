"""A trajectory cut by a time limit carries the fit's value from its cut: where the fit is wrong there, the
doubly robust bound misses the truth together in every dataset; valued at the worst total from the cut it
covers, and the held-out check then refuses the claim.

Independent truth: a two-state chain solved by hand. State 0 (cost 0) moves to state 1 with chance 0.05 per
step; state 1 is absorbing and costs 1 per step (the cost of a step is 1 when it lands in state 1). Episodes
are cut by a time limit of 20 steps (the value goes on), gamma 0.97: ``gamma^20 = 0.54``. From state 0,
``G_1 = 1 / (1 - gamma)`` and ``G_0 = 0.05 (1 + gamma G_1) / (1 - 0.95 gamma)``. Value features that cannot
tell the states apart (a constant) make the fit's value at the cut about the data's average cost-to-go,
far below the truth there.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict

from safe_cce.modules.features import PolynomialFeatures, StateFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.pipelines.offline_cce import certify_parameters
from safe_cce.prediction import LSTDQEvaluator
from safe_cce.prediction.functional.bounds import project_to_range, value_range

GAMMA, H, MOVE = 0.97, 20, 0.05
G1 = 1 / (1 - GAMMA)
G0 = MOVE * (1 + GAMMA * G1) / (1 - (1 - MOVE) * GAMMA)


class Constant(StateFeatures):
    dim = 1

    def features(self, obs):
        return torch.ones(*obs.shape[:-1], 1, dtype=obs.dtype)


def dataset(episodes: int, g: torch.Generator) -> TensorDict:
    """``episodes`` uniform-behaviour episodes of ``H`` steps from state 0, time-limited (truncated)."""
    move = torch.rand(episodes, H, generator=g) < MOVE
    state = torch.cat([torch.zeros(episodes, 1), (move.cumsum(1) > 0).float()], 1)  # [E, H + 1]
    T = episodes * H
    obs, nxt = state[:, :-1].reshape(T, 1), state[:, 1:].reshape(T, 1)
    step = torch.arange(H).repeat(episodes)
    return TensorDict({
        "observation": obs, "action": torch.randint(2, (T,), generator=g), "is_init": step == 0,
        "behaviour_prob": torch.full((T,), 0.5),
        "next": {"observation": nxt, "reward": torch.zeros(T, 1), "cost": nxt.clone(),
                 "terminated": torch.zeros(T, 1, dtype=torch.bool), "truncated": (step == H - 1)[:, None],
                 "done": (step == H - 1)[:, None]},
    }, batch_size=[T])


def test_cut_trajectories_valued_at_the_worst_total_cover_where_the_fit_does_not():
    g = torch.Generator().manual_seed(0)
    pop = SoftmaxPopulation(PolynomialFeatures(1, low=[0.0], high=[1.0]), 2)
    behaviour = torch.zeros(1, pop.param_dim)  # uniform: every ratio 1
    z = 1.6449  # one-sided 95%
    lo, hi = value_range(torch.tensor([0.0, 0.0]), torch.tensor([0.0, 1.0]), GAMMA, terminal=False)
    rng = torch.stack([lo, hi]).double()
    plain_miss = cut_miss = 0
    runs = 100
    for _ in range(runs):
        ev = LSTDQEvaluator(dataset(30, g), pop, Constant(), gamma=GAMMA, correction="doubly_robust",
                            signal_range=(torch.tensor([0.0, 0.0]), torch.tensor([0.0, 1.0])))
        out = ev(behaviour)
        plain = project_to_range(torch.cat([out["value"][:, None], out["constraint"]], -1).double(), rng)[0, 1]
        plain_miss += bool(plain + z * out["constraint_std"][0, 0] < G0)
        est, se, _ = ev.cut_estimates(behaviour)
        cut_miss += bool(project_to_range(est.double(), rng)[0, 1] + z * se[0, 1] < G0)
    # the fit's shared error at the cut: the plain bound misses in (nearly) every dataset
    assert plain_miss >= 0.9 * runs
    # the worst total from each cut: at most the level plus 3 binomial standard errors
    assert cut_miss <= runs * (0.05 + 3 * (0.05 * 0.95 / runs) ** 0.5)


def test_the_held_out_check_refuses_a_behaviour_whose_fitted_tail_is_wrong():
    """certify_parameters on the same data: at an alpha between the doubly robust bound and the truth the
    behaviour was certified feasible, though infeasible; now its G is also bounded with the cuts at the
    worst total, and nothing is claimed."""
    g = torch.Generator().manual_seed(1)
    pop = SoftmaxPopulation(PolynomialFeatures(1, low=[0.0], high=[1.0]), 2)
    ev = LSTDQEvaluator(dataset(60, g), pop, Constant(), gamma=GAMMA, correction="doubly_robust",
                        signal_range=(torch.tensor([0.0, 0.0]), torch.tensor([0.0, 1.0])))
    behaviour = torch.zeros(pop.param_dim)
    out = ev(behaviour[None])
    plain_bound = float(out["constraint"][0, 0] + 1.6449 * out["constraint_std"][0, 0])
    alpha = (plain_bound + G0) / 2
    assert plain_bound < alpha < G0  # the fitted tail would have certified an infeasible behaviour
    lo, hi = value_range(torch.tensor([0.0, 0.0]), torch.tensor([0.0, 1.0]), GAMMA, terminal=False)
    cert = certify_parameters({"fallback": behaviour}, ev, torch.tensor([alpha]), confidence=0.95,
                              signal_range=torch.stack([lo, hi]).double(), fallback="fallback")
    assert not cert["certified"] and cert["message"].startswith("NOT certified")
    assert cert["constraint_bound"][0] >= G0
    assert cert["candidates"][0]["cut_constraint_bound"][0] >= G0
    assert cert["candidates"][0]["theta"] == behaviour.tolist()  # each candidate checkable, returned or not


def test_data_whose_episodes_all_terminate_have_no_cut_bound():
    """Every episode ends in a termination (nothing follows, worth 0): there is no cut to value, so
    ``cut_estimates`` gives None and the held-out check is the doubly robust one alone."""
    g = torch.Generator().manual_seed(2)
    td = dataset(20, g)
    td["next", "terminated"] = td["next", "truncated"].clone()
    td["next", "truncated"] = torch.zeros_like(td["next", "truncated"])
    pop = SoftmaxPopulation(PolynomialFeatures(1, low=[0.0], high=[1.0]), 2)
    ev = LSTDQEvaluator(td, pop, Constant(), gamma=GAMMA, correction="doubly_robust")
    assert not ev.dr_cut.any() and ev.cut_estimates(torch.zeros(1, pop.param_dim)) is None
    # cut by the data's end instead: the last episode's last row is the one cut
    ev = LSTDQEvaluator(td[:-3], pop, Constant(), gamma=GAMMA, correction="doubly_robust")
    assert ev.dr_cut.nonzero().flatten().tolist() == [td.shape[0] - 4]


def test_the_improvement_from_the_cuts_values_the_policy_worst_and_the_reference_best():
    """cut_value_difference of a policy against itself (every ratio 1): each trajectory's paired difference is
    0 up to its cut, then ``gamma^H (worst - best)``; every episode here is cut at H = 20, so the mean is exactly
    ``-gamma^20 (hi - lo)`` of V's range, with no spread."""
    g = torch.Generator().manual_seed(3)
    td = dataset(20, g)
    td["next", "reward"] = 1 - td["next", "observation"]  # 1 per step while the chain stays in state 0
    pop = SoftmaxPopulation(PolynomialFeatures(1, low=[0.0], high=[1.0]), 2)
    ev = LSTDQEvaluator(td, pop, Constant(), gamma=GAMMA, correction="doubly_robust",
                        signal_range=(torch.tensor([0.0, 0.0]), torch.tensor([1.0, 1.0])))
    theta = torch.zeros(pop.param_dim)
    mean, se, _ = ev.cut_value_difference(theta[None], theta)
    assert torch.allclose(mean, torch.tensor([-GAMMA ** H / (1 - GAMMA)], dtype=mean.dtype), atol=1e-9)
    assert float(se.abs().max()) < 1e-9
    assert float(ev.paired_value_difference(theta[None], theta)[0].abs().max()) < 1e-12  # the fit's: no change
