"""The one-step signal range every certificate takes (safe_cce/certification/signal_range.py).

Against truth: hand cases for the range rules; exact evaluation of gymnasium's FrozenLake table for
the tabular pipeline on data whose held-out half missed a rare cost (before, the held-out half's own
range [0, 0] certified a policy at G <= 0 whose true G was 1.6 x alpha); the benchmark pipeline's parts
against the statistics of all the data.
"""
from __future__ import annotations

import pytest
import torch

from safe_cce.certification import (certified_tabular_cce, certify_tables, checked_signal_range, flat_cost_reason,
                                    split_trajectories)
from safe_cce.data import UniformBehaviour, collect
from safe_cce.prediction import TabularStatistics


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


def test_a_given_range_must_hold_the_data_and_replaces_it():
    lo, hi = checked_signal_range(torch.tensor([1.0, 0.0]), torch.tensor([1.0, 0.0]))
    assert lo.tolist() == [1.0, 0.0] and hi.tolist() == [1.0, 0.0] and lo.dtype == torch.float64
    lo, hi = checked_signal_range(torch.tensor([1.0, 0.0]), torch.tensor([1.0, 0.5]), ([0, 0], [1, 1]))
    assert lo.tolist() == [0.0, 0.0] and hi.tolist() == [1.0, 1.0]
    with pytest.raises(ValueError, match="holding the data's signals"):
        checked_signal_range(torch.tensor([1.0, 0.0]), torch.tensor([1.0, 0.5]), ([0, 0], [1, 0.4]))
    with pytest.raises(ValueError, match=r"each \[2\]"):
        checked_signal_range(torch.tensor([1.0, 0.0]), torch.tensor([1.0, 0.5]), ([0], [1]))
    with pytest.raises(ValueError, match="must be \\(low, high\\)"):
        checked_signal_range(torch.tensor([1.0, 0.0]), torch.tensor([1.0, 0.5]), "0 to 1")


def test_only_a_cost_that_never_varies_makes_a_range_uncertifiable():
    # a reward that never varies is no reason: only costs are bounded against alpha
    assert flat_cost_reason(torch.tensor([1.0, 0.0, 0.0]), torch.tensor([1.0, 1.0, 2.0])) is None
    why = flat_cost_reason(torch.tensor([0.0, 0.0, 3.0]), torch.tensor([1.0, 1.0, 3.0]))
    assert why.startswith("its cost(s) [1] never vary") and "every step's cost is 3" in why and "signal_range=" in why


def test_an_uncertifiable_certificate_certifies_nothing_and_says_why():
    import safe_cce_envs as envs

    env = envs.ThresholdMDP(batch_size=[100], horizon=20)
    stats = TabularStatistics.from_dataset(collect(env, UniformBehaviour(4), 20, seed=0), 400, 4)
    uniform = torch.full((1, 400, 4), 0.25, dtype=torch.float64)
    kw = dict(gamma=0.9, initial=env.model.initial)
    _, cert = certify_tables(uniform, ["uniform"], stats, [1e9], **kw)
    assert cert.certified  # the premise: an alpha nothing can break
    _, cert = certify_tables(uniform, ["uniform"], stats, [1e9], uncertifiable="no reason at all", **kw)
    assert not cert.certified and not cert.candidates[0]["certified"]
    assert cert.data["uncertifiable"] == "no reason at all"
    assert cert.message().startswith("NOT certified: no reason at all; returned the ")
    assert cert.candidates[0]["constraint_bound"][0] <= 1e9  # the bound is still computed and reported


def _frozen_lake(seed: int, frames: int):
    """The model, the behaviour table and the transitions of :func:`factories.frozen_lake_rare_cost`."""
    pytest.importorskip("gymnasium")
    from factories import frozen_lake_rare_cost

    from safe_cce.pipelines.offline_cce import offline_transitions

    case = frozen_lake_rare_cost(seed, frames)
    return case, case.behaviour, offline_transitions(case.data, num_actions=4, num_states=16)


def _exact_g(case, table16: torch.Tensor) -> float:
    return float(case.exact(table16)["constraint"][0])


def test_a_rare_cost_the_held_out_half_missed_bounds_the_tabular_certificate():
    """1,000 frames, 7 costs in the data and none in the held-out half of this split: with the held-out
    half's own range every candidate had a G bound of 0, and a policy was certified at alpha = 0.1 x the
    behaviour's G whose exact G was 1.6 x alpha. With the range of all the data no bound is 0, and
    whatever is claimed holds in truth."""
    case, behaviour, td = _frozen_lake(5, 1000)
    _, holdout = split_trajectories(td, 0.5, seed=5)
    assert td["next", "cost"].sum() > 0 and holdout["next", "cost"].sum() == 0  # the case itself
    initial = torch.eye(16, dtype=torch.float64)[0]
    g_b = _exact_g(case, behaviour)
    for alpha in (0.5 * g_b, 0.1 * g_b):
        res = certified_tabular_cce(td, 16, 4, [alpha], gamma=0.95, initial=initial, iterations=20, samples=60, seed=5)
        assert not res.certificate.certified or _exact_g(case, res.policy) <= alpha
        assert all(r["constraint_bound"][0] > 0 for r in res.certificate.candidates)


def test_a_cost_no_data_show_certifies_nothing_unless_its_range_is_given():
    """Seed 0, 1,000 frames: the behaviour never entered cell 3, so the data hold no cost at all. Before,
    every candidate was certified at G <= 0 (exact G of the returned policy 0.038, alpha 0.005)."""
    case, behaviour, td = _frozen_lake(0, 1000)
    assert td["next", "cost"].sum() == 0  # the case itself
    initial = torch.eye(16, dtype=torch.float64)[0]
    alpha = 0.1 * _exact_g(case, behaviour)
    res = certified_tabular_cce(td, 16, 4, [alpha], gamma=0.95, initial=initial, iterations=5, samples=30, seed=0)
    assert not res.certificate.certified and "never vary in the data" in res.certificate.message()
    # given the indicator's range, the check is made (and a cost of 1 where the data did not go is no
    # G bound of 0), and what it claims holds in truth
    res = certified_tabular_cce(td, 16, 4, [alpha], gamma=0.95, initial=initial, iterations=5, samples=30, seed=0,
                                signal_range=([0.0, 0.0], [1.0, 1.0]))
    assert "uncertifiable" not in res.certificate.data
    assert all(r["constraint_bound"][0] > 0 for r in res.certificate.candidates)
    assert not res.certificate.certified or _exact_g(case, res.policy) <= alpha
    with pytest.raises(ValueError, match="holding the data's signals"):
        certified_tabular_cce(td, 16, 4, [alpha], gamma=0.95, initial=initial, iterations=1, samples=10,
                              signal_range=([0.0, 0.0], [0.5, 1.0]))  # rewards of 1 lie outside it


def test_the_benchmark_pipeline_takes_the_range_of_all_the_data():
    """The data-scarce CMDP, seed 1, 10 trajectories: the search half of the split misses the data's
    cheapest step (cost 0.0008); the search's evaluator and the certificate take all the data's range."""
    from safe_cce.pipelines.config import FiniteCCEConfig
    from safe_cce.pipelines.finite_cce import build_finite_cce
    from safe_cce.pipelines.presets import cce_preset

    cfg = FiniteCCEConfig(benchmark="scarce_cmdp", env_kwargs={"seed": 1},
                          **{**cce_preset("scarce_cmdp"), "data_envs": 10, "data_steps": 50, "seed": 1010})
    parts = build_finite_cce(cfg)
    full = parts["statistics"]
    lo, hi = parts["signal_range"]
    assert torch.equal(lo, full.signal_min.double()) and torch.equal(hi, full.signal_max.double())
    search, _ = split_trajectories(parts["dataset"].transitions(), cfg.holdout_fraction, seed=cfg.seed)
    own = TabularStatistics.from_dataset(search, 50, 4)
    assert float(own.signal_min[1]) > float(full.signal_min[1])  # the case itself
    for fold in (parts, parts["cross_fit"]):
        st = fold["evaluator"].statistics
        assert torch.equal(st.signal_min.double(), lo) and torch.equal(st.signal_max.double(), hi)


def test_the_benchmark_pipeline_takes_a_declared_range_and_checks_it():
    """FiniteCCEConfig(signal_range=[lo, hi] per signal) replaces the data's range in the search's evaluator and
    the certificate; a malformed one, or one the data break, is refused with what to pass."""
    from safe_cce.pipelines.config import FiniteCCEConfig
    from safe_cce.pipelines.finite_cce import build_finite_cce

    base = dict(benchmark="threshold_mdp", iterations=1, samples=20, data_envs=20, data_steps=20, bootstrap=0)
    parts = build_finite_cce(FiniteCCEConfig(**base, signal_range=[-5, 12, -10, 6]))
    lo, hi = parts["signal_range"]
    assert lo.tolist() == [-5.0, -10.0] and hi.tolist() == [12.0, 6.0]
    st = parts["evaluator"].statistics
    assert st.signal_min.double().tolist() == [-5.0, -10.0] and st.signal_max.double().tolist() == [12.0, 6.0]
    for bad, match in (([0, 1], "4 finite numbers, a low and a high for each of the 2 signals"),
                       ([12, -5, -10, 6], "the low 12 above its high -5"),
                       ([-5, 12, -1, 6], "holding the data's signals")):  # the threshold MDP's costs reach -8
        with pytest.raises(ValueError, match=match):
            build_finite_cce(FiniteCCEConfig(**base, signal_range=bad))
