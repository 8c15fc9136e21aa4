"""A normal-approximation G bound needs its mean carried by enough trajectories (certify_parameters'
MIN_COST_EVENTS, LSTDQEvaluator.cost_events).

Truth: hand-computed effective counts, and gymnasium's exact FrozenLake-v1 table for a cost on entering
cell 3, a state the near-greedy behaviour can loop in, with datasets drawn from that table
(benchmarks/lstdq_coverage.simulate) and one-hot FLOAT observations, so the held-out check is the doubly
robust one of a continuous-state problem. There the behaviour's G is carried by about 3 effective held-out
trajectories, and its 95% bound alone missed the truth in 16% of 200 datasets.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from safe_cce.modules.features import StateFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.pipelines.offline_cce import MIN_COST_EVENTS, certify_parameters
from safe_cce.prediction.functional.doubly_robust import effective_events

pytestmark = pytest.mark.usefixtures("one_thread")


def test_effective_events_by_hand():
    """Two trajectories of two steps, gamma 0.5, costs (1, 0) and (0, 1). Policy 0 has ratio 2 at the last
    step: Y = (1, 0.5 * 2 * 1) = (1, 1), so (1 + 1)^2 / (1 + 1) = 2; policy 1 is the behaviour: Y = (1, 0.5),
    (1.5)^2 / 1.25 = 1.8. No cost at all: 0."""
    cost = torch.tensor([[1.0], [0.0], [0.0], [1.0]])
    log_ratio = torch.zeros(2, 4)
    log_ratio[0, 3] = torch.tensor(2.0).log()
    where = (torch.tensor([0, 0, 1, 1]), torch.tensor([0, 1, 0, 1]), 0.5, 2)
    torch.testing.assert_close(effective_events(cost, log_ratio, *where), torch.tensor([[2.0], [1.8]]))
    assert effective_events(torch.zeros(4, 1), log_ratio, *where).eq(0).all()


class _Raw(StateFeatures):
    dim = 16

    def features(self, obs):
        return obs.float()


@pytest.fixture(scope="module")
def frozen_lake_cell_3():
    gym = pytest.importorskip("gymnasium")
    from safe_cce.cmdp.exact import evaluate_policy
    from safe_cce.cmdp.solvers import value_iteration
    from safe_cce.cmdp.toy_text import toy_text_model

    model = toy_text_model(gym.make("FrozenLake-v1").unwrapped.P, lambda s: float(s == 3),
                           torch.eye(16, dtype=torch.float64)[0], 0.95)
    pop = SoftmaxPopulation(_Raw(), 4)
    best = value_iteration(model, model.reward).policy[:16].argmax(-1)
    theta = torch.zeros(4, 16)
    theta[best, torch.arange(16)] = 2.5
    theta = theta.reshape(-1)
    mu = pop.log_probs(theta[None], torch.eye(16)).exp()[0].double()
    g = float(evaluate_policy(model, torch.cat([mu, torch.full((1, 4), 0.25, dtype=torch.float64)]))["constraint"][0])
    return pop, theta, mu, g


def _behaviour_check(case, seed: int, frames: int = 5000):
    """The held-out doubly robust check of the behaviour at alpha just under its true G (a claim is false)."""
    import benchmarks.lstdq_coverage as coverage
    from safe_cce.certification.split import split_trajectories
    from safe_cce.pipelines.offline_cce import _signal_range, _step_range, offline_transitions
    from safe_cce.prediction import LSTDQEvaluator

    pop, theta, mu, g = case
    cells, coverage.COST_CELLS = coverage.COST_CELLS, (3,)
    try:
        td = coverage.simulate(mu.numpy(), frames, np.random.default_rng(seed))
    finally:
        coverage.COST_CELLS = cells
    td["observation"] = torch.eye(16)[td["observation"]]
    td["next", "observation"] = torch.eye(16)[td["next", "observation"]]
    td = offline_transitions(td, num_actions=4)
    search, hold = split_trajectories(td, 0.5, seed=seed)
    fit = LSTDQEvaluator(search, pop, _Raw(), gamma=0.95, seed=seed, prior="zero")
    ev = LSTDQEvaluator(hold, pop, _Raw(), gamma=0.95, seed=seed, correction="doubly_robust", control_variate=fit,
                        prior="zero")
    return certify_parameters({"fallback": theta}, ev, torch.tensor([0.999 * g]), confidence=0.95,
                              signal_range=_signal_range(td, 0.95, _step_range(td)), fallback="fallback", seed=seed)


def test_a_bound_resting_on_few_cost_carrying_trajectories_certifies_nothing(frozen_lake_cell_3):
    """Dataset 2: the behaviour's 95% bound (0.0435) lies under its true G (0.0509), so alone it certified the
    behaviour at alpha = 0.999 G, falsely; its G rests on 3.3 effective trajectories, and nothing is claimed."""
    c = _behaviour_check(frozen_lake_cell_3, 2)
    rec = c["candidates"][0]
    assert rec["constraint_bound"][0] < frozen_lake_cell_3[3]  # the case itself: the bound misses the truth
    assert rec["cost_events"][0] < MIN_COST_EVENTS and not c["certified"]
    assert "effective trajectories carrying each cost" in c["message"] and "collect more data" in c["message"]


def test_no_more_false_claims_than_the_level_allows_over_independent_datasets(frozen_lake_cell_3):
    """60 datasets of 5,000 frames, alpha just under the behaviour's true G, so every claim is false: a 95%
    level allows at most 6 of 60 (the binomial 95% quantile at p = 0.05). The bound alone made 10."""
    claims = sum(bool(_behaviour_check(frozen_lake_cell_3, seed)["certified"]) for seed in range(60))
    assert claims <= 6
