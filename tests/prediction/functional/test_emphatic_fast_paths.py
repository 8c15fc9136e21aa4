"""The fast paths of closed-form ETD (issue 12) against a plain per-transition loop and the dense path.

The truth here is computed independently: the ETD traces and the LSTD statistics
``A = sum_t b_t (phi_t - gamma phi_{t+1})^T``, ``c = sum_t b_t r_t^T`` by a Python loop over
transitions, one policy at a time, solved by ``torch.linalg.solve``.
"""
from __future__ import annotations

import pytest
import torch

from safe_cce.prediction.functional import emphatic
from safe_cce.prediction.functional._scan import linear_scan, reverse_linear_scan
from safe_cce.prediction.functional._sparse import PaddedRows, SparseAccumulator
from safe_cce.prediction.functional.emphatic import emphatic_lstd, emphatic_statistics

RTOL = 1e-9


def _loop_statistics(phi, nphi, sig, eta, gamma, lam, starts):
    """ETD(lambda)'s LSTD statistics of each policy by the paper's recursion, step by step."""
    N, T = eta.shape
    m, C = phi.shape[1], sig.shape[1]
    A = torch.zeros(N, m, m, dtype=torch.float64)
    c = torch.zeros(N, m, C, dtype=torch.float64)
    for n in range(N):
        F, b = 1.0, torch.zeros(m, dtype=torch.float64)
        for t in range(T):
            if t == 0 or bool(starts[t]):
                F, b = 1.0, torch.zeros(m, dtype=torch.float64)
            else:
                F = float(eta[n, t - 1]) * gamma * F + 1.0
            M = lam + (1.0 - lam) * F
            b = float(eta[n, t]) * (gamma * lam * b + M * phi[t])
            A[n] += torch.outer(b, phi[t] - gamma * nphi[t])
            c[n] += torch.outer(b, sig[t])
    return A, c


def _chain_data(T, m, N, seed, *, tiles=False, terminal_every=0, starts_every=0, zero_eta=False):
    """A random walk on a chain of m states: features, next features, signals, ratios, starts."""
    g = torch.Generator().manual_seed(seed)
    s = [int(torch.randint(m, (), generator=g))]
    for _ in range(T):
        s.append(min(m - 1, max(0, s[-1] + int(torch.randint(-1, 2, (), generator=g)))))
    s = torch.tensor(s)
    eye = torch.eye(m, dtype=torch.float64)
    if tiles:  # two active tiles per state (not one-hot: the general scatter path)
        eye = eye + 0.5 * eye.roll(1, 1)
    phi, nphi = eye[s[:-1]], eye[s[1:]].clone()
    starts = torch.zeros(T, dtype=torch.bool)
    if terminal_every:
        nphi[terminal_every - 1::terminal_every] = 0.0  # terminal next states have value 0
        starts[terminal_every::terminal_every] = True
    if starts_every:
        starts[::starts_every] = True
    sig = torch.randn(T, 3, generator=g, dtype=torch.float64)
    eta = 2.0 * torch.rand(N, T, generator=g, dtype=torch.float64)
    if zero_eta:
        eta[:, 5::11] = 0.0
    return phi, nphi, sig, eta, starts


def _rel(x, ref):
    return float((x - ref).abs().max() / ref.abs().max())


def test_lstd_matches_a_plain_loop_for_two_policies():
    phi, nphi, sig, eta, starts = _chain_data(60, 5, 2, seed=0, starts_every=25)
    gamma, lam = 0.9, 0.1
    A, c = _loop_statistics(phi, nphi, sig, eta, gamma, lam, starts)
    w_ref = torch.linalg.solve(A, c)
    for method in ("auto", "sparse", "dense"):
        A2, c2 = emphatic_statistics(phi, nphi, sig, eta, gamma, lam=lam, starts=starts, method=method)
        assert _rel(A2, A) < RTOL and _rel(c2, c) < RTOL, method
        w = emphatic_lstd(phi, nphi, sig, eta, gamma, lam=lam, starts=starts, method=method)
        assert _rel(w, w_ref) < RTOL, method


@pytest.mark.parametrize("case", [
    dict(),
    dict(terminal_every=97),
    dict(starts_every=333, zero_eta=True),
    dict(tiles=True, starts_every=250),
])
@pytest.mark.parametrize("chunk", [1, 12, 64, 1 << 15])
def test_chunked_lag_expansion_equals_the_dense_path(monkeypatch, case, chunk):
    # chunk = rows x policies per chunk (4 policies): 1 and 12 give one or three steps per chunk
    # (chunks that end inside the last lags of the data), 64 sixteen, 1 << 15 one chunk for all
    # the steps; the 500 steps visit all 12 states and hold starts / terminals of every case
    monkeypatch.setattr(emphatic, "_LAG_CHUNK", chunk)
    phi, nphi, sig, eta, starts = _chain_data(500, 12, 4, seed=1, **case)
    A_d, c_d = emphatic_statistics(phi, nphi, sig, eta, 0.95, lam=0.3, starts=starts, method="dense")
    A_s, c_s = emphatic_statistics(phi, nphi, sig, eta, 0.95, lam=0.3, starts=starts, method="sparse")
    assert _rel(A_s, A_d) < RTOL and _rel(c_s, c_d) < RTOL
    w_d = emphatic_lstd(phi, nphi, sig, eta, 0.95, lam=0.3, starts=starts, method="dense")
    w_s = emphatic_lstd(phi, nphi, sig, eta, 0.95, lam=0.3, starts=starts, method="sparse")
    assert _rel(w_s, w_d) < RTOL


def test_chunked_lag_expansion_against_the_loop_with_many_chunks(monkeypatch):
    monkeypatch.setattr(emphatic, "_LAG_CHUNK", 6)  # 3 steps per chunk for 2 policies
    phi, nphi, sig, eta, starts = _chain_data(80, 6, 2, seed=2, terminal_every=31)
    A, c = _loop_statistics(phi, nphi, sig, eta, 0.8, 0.5, starts)
    A2, c2 = emphatic_statistics(phi, nphi, sig, eta, 0.8, lam=0.5, starts=starts, method="sparse")
    assert _rel(A2, A) < RTOL and _rel(c2, c) < RTOL


def test_slowly_decaying_traces_fall_back_to_the_dense_path():
    # lam = 1 and ratios near 1/gamma: the traces barely decay, "auto" gives up the lag expansion
    phi, nphi, sig, eta, starts = _chain_data(400, 8, 3, seed=3)
    eta = 1.0 + 0.05 * eta
    A, c = _loop_statistics(phi, nphi, sig, eta, 0.9, 1.0, starts)
    A2, c2 = emphatic_statistics(phi, nphi, sig, eta, 0.9, lam=1.0, starts=starts, method="auto")
    assert _rel(A2, A) < RTOL and _rel(c2, c) < RTOL


def test_reverse_scan_is_the_backward_recursion_bit_for_bit():
    g = torch.Generator().manual_seed(4)
    for T in (1, 2, 31, 32, 33, 100, 1025):
        a = torch.rand(T, 3, 1, generator=g, dtype=torch.float64)
        a[::5] = 0.0
        u = torch.randn(T, 3, 2, generator=g, dtype=torch.float64)
        z = reverse_linear_scan(a, u)
        # the previous implementation: the forward scan of the time-reversed sequence
        ar = torch.cat([a.new_zeros(1, 3, 1), a[1:].flip(0)])
        assert torch.equal(z, linear_scan(ar, u.flip(0)).flip(0)), T
        ref = torch.zeros_like(u)
        nxt = torch.zeros(3, 2, dtype=torch.float64)
        for t in range(T - 1, -1, -1):  # z_t = u_t + a_{t+1} z_{t+1}
            nxt = u[t] + (a[t + 1] * nxt if t + 1 < T else 0.0)
            ref[t] = nxt
        torch.testing.assert_close(z, ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("tiles", [False, True])
def test_accumulator_with_an_offset_adds_the_pairs_of_those_steps(tiles):
    phi, nphi, _, eta, _ = _chain_data(50, 6, 3, seed=5, tiles=tiles, terminal_every=17)
    gamma, m, lag, start, n = 0.9, 6, 4, 10, 20
    phiP = PaddedRows.from_dense(phi)
    dP = PaddedRows.combine(phiP, 1.0, PaddedRows.from_dense(nphi), -gamma)
    acc = SparseAccumulator(phiP, dP, m, 3, torch.float64, "cpu")
    g = eta.t()[start:start + n].contiguous()
    acc.add_lag(lag, g, start=start)
    d = phi - gamma * nphi
    ref = torch.zeros(3, m, m, dtype=torch.float64)
    for i, k in enumerate(range(start, start + n)):
        ref += g[i].view(3, 1, 1) * torch.outer(phi[k], d[k + lag])
    torch.testing.assert_close(acc.result(), ref, rtol=1e-12, atol=1e-12)


def test_tabular_importance_ratios_from_the_normalised_table():
    """The tabular softmax's pi(a_t|s_t) picked from its [N, S, A] table equals the generic
    gather of the [N, T, A] log-probabilities bit for bit, and pi/mu by hand."""
    from safe_cce.modules.features import OneHotFeatures
    from safe_cce.modules.policies import PolicyPopulation, SoftmaxPopulation

    g = torch.Generator().manual_seed(0)
    for S, A, tau in ((50, 2, 1.0), (40, 4, 0.7)):
        pop = SoftmaxPopulation(OneHotFeatures(S), A, temperature=tau)
        theta = 3 * torch.randn(8, pop.param_dim, generator=g)
        obs, act = torch.randint(0, S, (500,), generator=g), torch.randint(0, A, (500,), generator=g)
        fast = pop.log_probs_of_actions(theta, obs, act)
        assert torch.equal(fast, PolicyPopulation.log_probs_of_actions(pop, theta, obs, act))
        w = theta.reshape(8, A, S) / tau
        by_hand = w[:, act, obs] - torch.logsumexp(w[:, :, obs], dim=1)
        torch.testing.assert_close(fast, by_hand, rtol=0, atol=1e-5)
