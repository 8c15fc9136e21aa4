"""The skewness-corrected quantile of a normal-approximation bound (functional/bounds.py: skewness_of_mean,
skew_corrected_z) against coverage measured over many samples of skewed terms with a known mean, and the
projection onto the attainable range (project_to_range)."""
from __future__ import annotations

from statistics import NormalDist

import torch

from safe_cce.prediction.functional.bounds import project_to_range, skew_corrected_z, skewness_of_mean

F64 = torch.float64


def test_skewness_of_a_mean_by_hand():
    # terms 0, 0, 0, 4: centred -1, -1, -1, 3; m2 = 3, m3 = 6; skewness 6 / 3^1.5; of the mean of 4: / 2
    got = skewness_of_mean(torch.tensor([[0.0, 0.0, 0.0, 4.0], [1.0, 1.0, 1.0, 1.0]], dtype=F64))
    torch.testing.assert_close(got, torch.tensor([6 / 3**1.5 / 2, 0.0], dtype=F64))


def test_the_corrected_upper_bound_covers_closer_to_its_level_on_right_skewed_terms():
    # 20,000 samples of n = 50 terms with mean 1: exponential, and sparse (10% nonzero, 10 x exponential, like
    # importance-weighted costs); mean + z SE at 95% undercovers (measured 0.908 / 0.785), the corrected quantile
    # less so (0.931 / 0.849); on the other side (a lower bound) these terms need no widening and get none
    g = torch.Generator().manual_seed(0)
    R, n, z = 20000, 50, NormalDist().inv_cdf(0.95)
    expo = torch.empty(R, n, dtype=F64).exponential_(generator=g)
    sparse = 10 * (torch.rand(R, n, generator=g, dtype=F64) < 0.1) * torch.empty(R, n, dtype=F64).exponential_(
        generator=g)
    for x in (expo, sparse):
        m, se, k = x.mean(1), x.std(1) / n**0.5, skewness_of_mean(x, 1)
        plain = (m + z * se >= 1).to(F64).mean()
        corrected = (m + skew_corrected_z(z, k, 1) * se >= 1).to(F64).mean()
        assert plain < 0.93 and corrected > plain + 0.02, (plain, corrected)
        assert torch.equal(skew_corrected_z(z, k, -1)[k > 0], torch.full_like(k[k > 0], z))
    # never narrower than the plain quantile, whatever the skewness
    k = torch.linspace(-3, 3, 13, dtype=F64)
    assert (skew_corrected_z(z, k, 1) >= z).all() and (skew_corrected_z(z, k, -1) >= z).all()


def test_projection_keeps_a_bound_valid_and_inside_the_range():
    # a truth mu in [0, 20]; estimates E ~ N(mu, 4^2) at mu = 0.5: E + z s covers mu in 95%, the projected bound
    # in no fewer runs, and never below 0
    g = torch.Generator().manual_seed(1)
    mu, s, z = 0.5, 4.0, NormalDist().inv_cdf(0.95)
    E = mu + s * torch.randn(50000, 1, generator=g, dtype=F64)
    rng = torch.tensor([[0.0], [20.0]], dtype=F64)
    raw, proj = E + z * s, project_to_range(E, rng) + z * s
    assert ((proj >= mu) | ~(raw >= mu)).all()  # wherever the raw bound covers, the projected one does
    assert float((proj >= mu).to(F64).mean()) >= float((raw >= mu).to(F64).mean())
    assert float(proj.min()) >= z * s
