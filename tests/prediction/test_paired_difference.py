"""LSTDQEvaluator.paired_value_difference (a value difference's standard error paired over the same trajectories)
against the spread of that difference over independent datasets of a random CMDP, and certify_parameters'
improvement test on it (hand-made estimates)."""
from __future__ import annotations

import torch
from tensordict import TensorDict
from factories import random_cmdp, simulate

from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.pipelines.offline_cce import certify_parameters
from safe_cce.prediction import LSTDQEvaluator

F64 = torch.float64


def test_the_paired_standard_error_is_the_spread_of_the_difference_over_datasets():
    # 100 datasets of 300 episodes from a 5-state CMDP (uniform behaviour); 3 policies near uniform against a
    # reference among them; plain and self-normalised corrections
    S, A, gamma = 5, 2, 0.9
    m = random_cmdp(S, A)
    pop = SoftmaxPopulation(OneHotFeatures(S), A)
    theta = 0.4 * torch.randn(3, pop.param_dim, generator=torch.Generator().manual_seed(1))
    reference = theta[0] + 0.3 * torch.randn(pop.param_dim, generator=torch.Generator().manual_seed(4))
    mu = torch.full((S, A), 1.0 / A, dtype=F64)
    g = torch.Generator().manual_seed(5)
    for corr in ("doubly_robust", "weighted_doubly_robust"):
        diffs, paired, unpaired = [], [], []
        for _ in range(100):
            data = simulate(m, mu, 300, g)
            ev = LSTDQEvaluator(data, pop, OneHotFeatures(S), gamma=gamma, correction=corr)
            out, ref = ev(theta), ev(reference[None])
            diffs.append(out["value"] - ref["value"])
            paired.append(ev.paired_value_difference(theta, reference)[0])
            unpaired.append((out["value_std"] ** 2 + ref["value_std"] ** 2).sqrt())
        diffs, paired, unpaired = torch.stack(diffs), torch.stack(paired), torch.stack(unpaired)
        ratio = paired.mean(0) / diffs.std(0)  # 100 datasets measure a spread to about 7%
        assert ((ratio > 0.8) & (ratio < 1.25)).all(), (corr, ratio)
        # what the estimates share cancels: the paired error is well below the unpaired one
        assert (paired.mean(0) < 0.7 * unpaired.mean(0)).all(), (corr, paired.mean(0), unpaired.mean(0))
    # against itself: no difference, no error; LSTDQ alone gives no per-trajectory terms
    assert float(ev.paired_value_difference(reference[None], reference)[0].abs().max()) < 1e-12
    assert LSTDQEvaluator(data, pop, OneHotFeatures(S), gamma=gamma).paired_value_difference(theta, reference) is None


class _Paired:
    """Estimates with value std 1 each, a given paired std of the difference from the last candidate."""

    def __init__(self, value, diff_std):
        self.value, self.diff_std = torch.tensor(value, dtype=F64), torch.tensor(diff_std, dtype=F64)

    def __call__(self, theta):
        n = theta.shape[0]
        return TensorDict(value=self.value[:n], constraint=torch.full((n, 1), 0.5, dtype=F64),
                          value_std=torch.ones(n, dtype=F64), constraint_std=torch.full((n, 1), 1e-3, dtype=F64),
                          batch_size=[n])

    def paired_value_difference(self, theta, reference):
        return self.diff_std[: theta.shape[0]], torch.zeros(theta.shape[0], dtype=F64)


def test_the_improvement_on_the_fallback_is_tested_on_the_paired_difference():
    rng = torch.tensor([[0.0, 0.0], [20.0, 20.0]], dtype=F64)
    cand = {"search": torch.zeros(2), "fallback": torch.ones(2)}
    # V 10.5 against 10.0 with value std 1 each: 10.5 - 2.24 never beats 10.0 unpaired; paired std 0.1 does
    cert = certify_parameters(cand, _Paired([10.5, 10.0], [0.1, 0.0]), torch.tensor([2.0]), confidence=0.95,
                              signal_range=rng, fallback="fallback")
    assert cert["choice"] == "search" and cert["certified"]
    z = cert["z"]
    assert abs(cert["candidates"][0]["improvement_bound"] - (0.5 - z * 0.1)) < 1e-12
    # a paired std of 0.3 leaves 0.5 - 2.24 x 0.3 < 0: the fallback stays
    cert = certify_parameters(cand, _Paired([10.5, 10.0], [0.3, 0.0]), torch.tensor([2.0]), confidence=0.95,
                              signal_range=rng, fallback="fallback")
    assert cert["choice"] == "fallback" and cert["certified"]
