"""Attainable estimates only (issue 20.4): an estimate outside the range the data allow is never
feasible and never an elite, and the evaluators flag it."""
import torch
from tensordict import TensorDict

import safe_cce_envs as envs
from safe_cce.cem import ConstrainedCEM, GaussianSearchDistribution
from safe_cce.cem.modules import EliteSelector
from safe_cce.data import UniformBehaviour, collect
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction import OffPolicyEvaluator
from safe_cce.prediction.functional.bounds import attainable, value_range


def test_value_range_is_the_signal_range_over_one_minus_gamma_with_zero_when_paths_end():
    lo, hi = value_range(torch.tensor([1.0, 0.5]), torch.tensor([2.0, 3.0]), 0.9, terminal=False)
    assert torch.allclose(lo, torch.tensor([10.0, 5.0], dtype=torch.float64))
    assert torch.allclose(hi, torch.tensor([20.0, 30.0], dtype=torch.float64))
    lo, _ = value_range(torch.tensor([1.0, 0.5]), torch.tensor([2.0, 3.0]), 0.9, terminal=True)
    assert lo.tolist() == [0.0, 0.0]  # a path that ends collects nothing more


def test_an_impossible_estimate_is_never_feasible_nor_elite():
    # sample 0 claims the best value with a cheap constraint but is unattainable
    td = TensorDict(value=torch.tensor([100.0, 1.0, 2.0, 3.0]), constraint=torch.tensor([[-5.0], [0.0], [0.0], [9.0]]),
                    attainable=torch.tensor([False, True, True, True]), batch_size=[4])
    td.set_non_tensor("num_elites", 2)
    out = EliteSelector(thresholds=[1.0])(td)
    assert not bool(out["feasible"][0]) and int(out["elite_rank"][0]) == -1
    assert out["feasible"].tolist() == [False, True, True, False]
    assert out["elite_rank"].tolist() == [-1, 1, 0, -1]  # the two attainable feasible ones, best first


def test_no_attainable_sample_leaves_the_distribution_unchanged():
    def evaluator(theta):
        n = theta.shape[0]
        return TensorDict(value=torch.ones(n), constraint=torch.zeros(n, 1),
                          attainable=torch.zeros(n, dtype=torch.bool), batch_size=[n])
    dist = GaussianSearchDistribution(torch.zeros(3))
    cem = ConstrainedCEM(evaluator, dist, 1.0, num_samples=20, elite_fraction=0.2, seed=0)
    metrics = cem.step()
    assert torch.equal(dist.mean, torch.zeros(3))
    assert int(metrics["num_feasible"]) == 0 and not bool(metrics["mean_feasible"])


def test_the_off_policy_evaluator_flags_estimates_outside_the_data_range():
    env = envs.ThresholdMDP(batch_size=[50], horizon=20)
    data = collect(env, UniformBehaviour(4), 20, seed=0)
    pop = SoftmaxPopulation(OneHotFeatures(env.num_states), env.num_actions)
    ev = OffPolicyEvaluator(data, pop, OneHotFeatures(env.num_states), gamma=env.gamma,
                            initial_features=env.model.initial.double(), method="etd-lstd")
    out = ev(torch.zeros(4, pop.param_dim))
    td = data.transitions()
    signals = torch.cat([td["next", "reward"], td["next", "cost"]], -1).double()
    lo = signals.amin(0) / (1 - env.gamma)
    hi = signals.amax(0) / (1 - env.gamma)
    if td["next", "terminated"].any():
        lo, hi = lo.clamp_max(0), hi.clamp_min(0)
    totals = torch.cat([out["value"][:, None], out["constraint"]], -1).double()
    inside = ((totals >= lo - 1e-6) & (totals <= hi + 1e-6)).all(-1)
    assert out["attainable"].tolist() == inside.tolist()
    # and the flag itself against a hand-made case
    assert attainable(torch.tensor([[hi[0] + 1.0, lo[1]]]), torch.stack([lo, hi])).tolist() == [False]
