"""Confidence bounds of tabular estimates that hold at small counts, batched over policies.

The tabular evaluator values a policy ``pi`` exactly on the empirical model ``(P^, r^)`` built
from the data's counts. This module turns that certainty-equivalent (CE) estimate into a
pessimistic bound: a lower bound of the value (or an upper bound of a cost-to-go being
minimised) and an upper bound of every constraint. Four constructions (``BOUNDS``):

``"delta"``
    ``G^ + z std`` with the first-order (delta-method) standard error: tight at large counts,
    but a large-sample approximation, not a bound, when pairs have a few visits.

``"certificate"``: for ONE policy chosen independently of the data (the held-out part of a
    split, :mod:`safe_cce.certification`). The simulation lemma gives the exact identity
    ``V_P - V^ = (I - gamma P^_pi)^-1 [pi . e]`` with the per-pair error
    ``e(s, a) = mean over the n(s, a) visits of y - E[y]``, ``y = r + gamma V_P(s')``; for a fixed
    policy ``V_P`` is a fixed function, so each ``e(s, a)`` is a mean of ``n`` independent
    variables of range ``R = span(r) + gamma span(V_P)``. Two bounds, the first at level
    ``delta / 4`` and the second at ``3 delta / 4`` (each shared by the ``K`` constraints: the
    claim is that all of them hold, with probability ``1 - delta``; the value's bound is made at
    the same per-signal level), and the smaller is returned:

    * Hoeffding per pair, union over pairs and signals:
      ``|e| <= R h(n)``, ``h(n) = min(1, sqrt(log(2 S A K / delta') / (2 n)))``, so
      ``|V_P - V^| <= R sum_{s,a} rho(s,a) h(n(s,a))`` (``rho``: the policy's discounted
      occupancy in the empirical model). Valid at every count; it decides only when the data
      are very thin, being loose at large counts (errors add linearly over pairs).
    * The delta method's quadrature ``z sqrt(sum rho^2 v / n)`` (``z`` the normal quantile at
      ``3 delta / (4 K)``), with each pair's variance ``v`` its sample variance floored at
      ``R^2 / (64 n)``: the variance a successor at the range's end with mass ``1 / (64 n)``
      adds, which ``n`` visits would most likely not show (the range bound ``R^2 / 4`` for
      single visits). Without the floor, pairs seen a few times with one successor claim zero
      variance: on a 50-state random CMDP with nearly deterministic behaviour data, the plain
      delta bound at a nominal 2.5% missed the true G of a policy far from the behaviour in
      4-6% of 100 datasets (200 and 2000 trajectories); floored at ``R^2 / (4 n)``,
      ``R^2 / (16 n)`` or ``R^2 / (80 n)`` it missed in 0, 0 and 1% (at 50 and 500
      trajectories). The floor is the whole width on a deterministic problem: on the threshold
      MDP (seeds 0-4) the certified run reached 98.0-98.2% of the optimum with ``R^2 / (16 n)``
      and 99.0-99.2% with ``R^2 / (64 n)`` (no floor: 99.3-99.9%).

    ``span(V_P)`` is unknown; it is bounded self-consistently from the same identity
    (``span(V_P) <= span(V^) + 2 R max_s W(s)``, ``W = (I - gamma P^_pi)^-1 pi h``) and by the
    range the data allow, ``[min signal, max signal] / (1 - gamma)``; the quadrature uses the
    plug-in ``R^ = span(r) + gamma span(V^)``. The quadrature is a first-order approximation
    (its plug-ins: ``rho``, the empirical successor values, the variances); the coverage is
    measured in the tests on small CMDPs over many datasets.

``"bernstein"``: for ONE policy chosen independently of the data, as ``"certificate"``, with the
    quadrature replaced by an empirical Bernstein bound of the whole weighted sum, so that a successor
    the data never show is charged. The error ``V^ - V_P = sum_p rho(p) e(p)`` is a sum of
    ``sum_p n(p)`` independent centred terms ``rho(p) (y - E y) / n(p)``, each at most
    ``b = R max_p rho(p) / n(p)`` in size. Bernstein's inequality bounds it by
    ``sqrt(2 L sigma^2) + b L / 3`` (``L = log(2 K / delta')``, ``sigma^2 = sum rho^2 Var(y) / n``),
    and the lower tail of the sample variance (a sum of non-negative terms, Maurer 2003) bounds the
    unknown ``sigma`` by the observed ``sqrt(sigma^2^) + sqrt(2 L) b``: together
    ``sqrt(2 L sigma^2^) + 7 b L / 3``, the form of Maurer and Pontil's empirical Bernstein bound
    (2009) for pairs of unequal weight and count (with ``n - 1`` in ``b``; single visits at
    Popoviciu's ``R^2 / 4``). The linear term is what the floor lacks: data showing one successor
    ``n`` times hide, at level ``delta``, a successor of mass about ``L / n`` at the range's end, and
    the hidden masses over all pairs obey ``sum_p n(p) q(p) <= L`` jointly, so their worst effect is
    ``R L max_p rho(p) / n(p)``: the largest occupancy per visit, not the sum over pairs. No valid
    bound can be narrower than that on data that look deterministic. The weights ``rho`` are the
    empirical occupancy (as in the quadrature); the coverage, the trap included, is measured in the
    tests. Costs what ``"certificate"`` costs. Its price: on the finite recipes' data it is several
    times wider than the floored quadrature (README "a known limit").

``"robust"``: for EVERY policy at once, so it survives a search over thousands of candidates on
    the same data: the pessimistic value over the rectangular confidence set of models
    ``{P : ||P(.|s,a) - P^(.|s,a)||_1 <= eps(n)}`` (Weissman et al. 2003:
    ``eps = sqrt(2 (m log 2 + log(1 / delta')) / n)``, ``m = S + 1`` outcomes with termination),
    and signal means within Hoeffding intervals. The inner maximisation over an L1 ball is at
    most ``(eps / 2) span(U)``, so the robust fixed point is bounded by the CE solution plus two
    more right-hand sides of the same batched solve, ``sum_a pi eps / 2`` and ``sum_a pi h``,
    with ``span(U)`` bounded self-consistently as above. Costs one solve with two extra columns.

Pairs the data never visit are valued at the worst observed signal forever in the CE
estimate already (no bonus needed there); all bounds take the observed signal range as the true
range (pass ``signal_range`` to the evaluator when it is known to be wider). A start
distribution estimated from the data adds a Hoeffding (certificate) or Weissman (robust) term.
Trajectory data visit pairs a random number of times; the bounds treat the counts as given
(the usual "stack of samples" argument), without the extra log factor a union over counts adds.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import torch

__all__ = ["BOUNDS", "Z_ATTAINABLE", "BoundInputs", "certificate_bound", "bernstein_bound", "robust_bound", "pessimistic_direction",
           "delta_bound", "value_range", "attainable", "project_to_range", "skewness_of_mean", "skew_corrected_z"]

BOUNDS = ("delta", "certificate", "bernstein", "robust")
# the certificate's share of delta for its Hoeffding part (the rest goes to the quadrature): the
# Hoeffding part decides only on very thin data, where its log factor hardly moves with the share
HOEFFDING_SHARE = 0.25



def pessimistic_direction(num_signals: int, maximize: bool, dtype=torch.float64) -> torch.Tensor:
    """``[C]``: -1 where a lower value is pessimistic (the objective, when maximised), else +1."""
    sign = torch.ones(num_signals, dtype=dtype)
    if maximize:
        sign[0] = -1.0
    return sign


def skewness_of_mean(terms: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """The skewness of a mean of independent ``terms`` along ``dim``: the terms' sample skewness over ``sqrt(n)``.

    Examples:
        >>> round(float(skewness_of_mean(torch.tensor([0.0, 0.0, 0.0, 4.0]))), 4)  # terms' skewness 1.1547
        0.5774
    """
    n = terms.shape[dim]
    centred = terms - terms.mean(dim, keepdim=True)
    m2, m3 = centred.pow(2).mean(dim), centred.pow(3).mean(dim)
    skew = torch.where(m2 > 0, m3 / m2.clamp_min(torch.finfo(terms.dtype).tiny).pow(1.5), torch.zeros_like(m3))
    return skew / n**0.5


def skew_corrected_z(z, skewness: torch.Tensor, direction) -> torch.Tensor:
    """The quantile a one-sided normal-approximation bound ``estimate + direction z' SE`` needs for a skewed mean.

    The studentized mean ``T = (mean - mu) / SE`` of terms with skewness ``gamma`` has the Edgeworth
    expansion ``P(T <= x) = Phi(x) + gamma (2 x^2 + 1) phi(x) / (6 sqrt n) + O(1 / n)`` (Hall 1983):
    right-skewed terms (a cost weighted by heavy-tailed importance ratios) make ``T`` left-skewed, since
    a sample that missed the heavy paths has both its mean and its spread low, and an upper bound
    ``mean + z SE`` then covers less often than ``Phi(z)``. The corrected quantile
    ``z' = z + max(0, direction kappa) (2 z^2 + 1) / 6``, ``kappa = gamma / sqrt(n)`` the skewness of the
    mean (:func:`skewness_of_mean`), restores the level to second order; it never narrows a bound
    (a favourable skew estimated from the same sample is not relied on).

    Args:
        z: the normal quantile (a number or a tensor broadcasting with ``skewness``).
        skewness: the mean's skewness ``kappa``.
        direction: +1 for an upper bound (a cost), -1 for a lower bound (a value maximised).

    Examples:
        >>> skew_corrected_z(2.0, torch.tensor([0.3, -0.3]), 1)
        tensor([2.4500, 2.0000])
    """
    z = torch.as_tensor(z, dtype=skewness.dtype, device=skewness.device)
    return z + (torch.as_tensor(direction, dtype=skewness.dtype) * skewness).clamp_min(0.0) * (2 * z**2 + 1) / 6


def delta_bound(totals: torch.Tensor, std: torch.Tensor, confidence: float, maximize: bool) -> torch.Tensor:
    """``[N, C]`` the ``"delta"`` bound: each estimate moved ``z std`` to its pessimistic side, ``z`` the
    normal quantile of ``confidence`` shared (Bonferroni) over the ``C`` signals.

    Examples:
        >>> delta_bound(torch.tensor([[1.0, 2.0]]), torch.tensor([[0.1, 0.1]]), 0.95, maximize=True)
        tensor([[0.8040, 2.1960]])
    """
    C = totals.shape[-1]
    z = NormalDist().inv_cdf(1 - (1 - confidence) / C)
    return totals + pessimistic_direction(C, maximize).to(totals) * z * std


def value_range(signal_min: torch.Tensor, signal_max: torch.Tensor, gamma: float,
                terminal: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """``([C], [C])``: the smallest and largest discounted total the signal range allows.

    ``[min signal, max signal] / (1 - gamma)``, widened to include 0 when trajectories can
    terminate (a terminated path collects nothing more).
    """
    lo, hi = signal_min.double() / (1 - gamma), signal_max.double() / (1 - gamma)
    if terminal:
        lo, hi = lo.clamp_max(0.0), hi.clamp_min(0.0)
    return lo, hi


# standard errors an unbiased, noisy estimate may lie outside the attainable range by (``attainable``'s
# ``slack``): its noise, one-sided 1 in 10^6; a wider miss is an artefact, whatever its level
Z_ATTAINABLE = NormalDist().inv_cdf(1 - 1e-6)


def attainable(totals: torch.Tensor, value_range: torch.Tensor, rtol: float = 1e-6,
               slack: torch.Tensor | None = None) -> torch.Tensor:
    """``[N]`` bool: every estimate of ``totals`` ``[N, C]`` lies in ``value_range`` ``[2, C]``
    (lows, highs), up to ``rtol`` of the range's width for rounding and ``slack`` ``[N, C]``.

    ``slack`` is for an unbiased but noisy estimate (doubly robust): :data:`Z_ATTAINABLE` of its
    standard errors. A truth at the range's edge (every policy's G = 0 when no cost was ever seen;
    V = -1 / (1 - gamma) when every reward is -1 and no path ends) has such an estimate outside the
    range half the time, by sampling noise, not as the artefact (CartPole V = 126.7 <= 20) that the
    check is for.

    Examples:
        >>> attainable(torch.tensor([[5.0, 1.0], [21.0, 1.0]]), torch.tensor([[0.0, 0.0], [20.0, 20.0]]))
        tensor([ True, False])
        >>> attainable(torch.tensor([[20.5, 1.0]]), torch.tensor([[0.0, 0.0], [20.0, 20.0]]),
        ...            slack=torch.tensor([[1.0, 1.0]]))
        tensor([True])
    """
    lo, hi = value_range[0].to(totals), value_range[1].to(totals)
    tol = rtol * (hi - lo).clamp_min(1.0)
    if slack is not None:
        tol = tol + slack.to(totals).clamp_min(0.0)
    return ((totals >= lo - tol) & (totals <= hi + tol)).all(-1)


def project_to_range(totals: torch.Tensor, value_range: torch.Tensor) -> torch.Tensor:
    """``totals`` ``[N, C]`` clipped into ``value_range`` ``[2, C]`` (lows, highs): what a normal-approximation bound
    is built from.

    For a truth ``mu`` in ``[lo, hi]`` the bound ``clip(E) + z s`` fails (lies below ``mu``) only where
    ``E + z s`` does: below ``lo`` the clip raises ``E``, above ``hi`` it gives ``hi + z s >= mu``. So the
    projection never makes a bound less valid, and no bound claims more than the range allows: a noisy
    doubly robust G of -77.5 +- 26 (Pendulum-v1, costs >= 0, one heavy path) gave the bound -19.2
    unprojected, 58 projected.

    Examples:
        >>> project_to_range(torch.tensor([[-77.5, 5.0]]), torch.tensor([[0.0, 0.0], [20.0, 20.0]]))
        tensor([[0., 5.]])
    """
    lo, hi = value_range[0].to(totals), value_range[1].to(totals)
    return torch.maximum(torch.minimum(totals, hi), lo)


def _span(U: torch.Tensor, terminal: bool = True) -> torch.Tensor:
    """``[N, C]`` span of state values ``[N, S, C]``, with the terminal value 0 when paths can end."""
    if not terminal:
        return U.amax(1) - U.amin(1)
    return U.amax(1).clamp_min(0.0) - U.amin(1).clamp_max(0.0)


@dataclass
class BoundInputs:
    """What every bound reads from one batched evaluation (all float64).

    Attributes:
        U: ``[N, S, C]`` CE state values (reward, then costs).
        totals: ``[N, C]`` CE estimates ``beta . U``.
        rho: ``[N, P]`` discounted occupancy of each pair ``P = S A`` in the empirical model.
        n_pair: ``[P]`` visits per pair.
        signal_span: ``[C]`` observed range of each one-step signal.
        range_lo, range_hi: ``[C]`` the attainable range of a total (:func:`value_range`).
        gamma: the discount.
        num_starts: trajectory starts behind an estimated start distribution; None if it was given.
        initial: ``[S]`` the start distribution the totals use.
        terminal: whether the data hold terminated transitions (a value 0 after them).
    """

    U: torch.Tensor
    totals: torch.Tensor
    rho: torch.Tensor
    n_pair: torch.Tensor
    signal_span: torch.Tensor
    range_lo: torch.Tensor
    range_hi: torch.Tensor
    gamma: float
    num_starts: float | None
    initial: torch.Tensor
    terminal: bool = True

    @property
    def span_cap(self) -> torch.Tensor:
        """``[C]`` the largest span a value function can have."""
        return self.range_hi - self.range_lo


def hoeffding_radius(n: torch.Tensor, log_term: float) -> torch.Tensor:
    """``min(1, sqrt(log_term / (2 n)))`` for visited pairs, 0 for unvisited ones (valued at worst)."""
    return torch.where(n > 0, (log_term / (2 * n.clamp_min(1))).sqrt().clamp_max(1.0), torch.zeros_like(n))


def certificate_bound(inputs: BoundInputs, W_h: torch.Tensor, h: torch.Tensor, var_pair: torch.Tensor,
                      delta: float, sign: torch.Tensor) -> torch.Tensor:
    """The fixed-policy certificate: ``[N, C]`` bounds (see the module docstring).

    Args:
        inputs: the evaluation's :class:`BoundInputs`.
        W_h: ``[N, S]`` solution of ``(I - gamma P^_pi) W = sum_a pi h``.
        h: ``[P]`` the Hoeffding radii (:func:`certificate_radius`).
        var_pair: ``[P, N, C]`` sample variance of ``y = r + gamma U(s')`` per pair (NaN or any
            value where ``n < 2``).
        delta: the total error probability, shared by the constraints.
        sign: ``[C]`` :func:`pessimistic_direction`.

    Returns:
        ``[N, C]``: the pessimistic end of each estimate's confidence interval.
    """
    U, g, n = inputs.U, inputs.gamma, inputs.n_pair
    N, S, C = U.shape
    span_sig = inputs.signal_span.double()[None]  # [1, C]
    R, hoeffding = _hoeffding_part(inputs, W_h, h, delta)
    K = max(C - 1, 1)
    # the errors add in quadrature over pairs (the delta method), each pair's variance its sample
    # variance floored at R^2 / (64 n): what a successor too rare to show in n visits could hide
    # (the range bound R^2 / 4 for single visits)
    z = NormalDist().inv_cdf(1 - (1 - HOEFFDING_SHARE) * delta / K)  # one-sided, shared by the K constraints
    visited = n > 0
    rho_v, n_v = inputs.rho[:, visited], n[visited]  # [N, P'], [P']
    R_hat = span_sig + g * _span(U, inputs.terminal)  # [N, C], the plug-in range
    v = torch.maximum(var_pair[visited].nan_to_num(0.0).clamp_min(0), R_hat[None] ** 2 / (64 * n_v[:, None, None]))
    v = torch.where(n_v[:, None, None] >= 2, v, R_hat[None] ** 2 / 4)
    sigma2 = torch.einsum("np,pnc->nc", rho_v ** 2, v / n_v[:, None, None])
    if inputs.num_starts is not None:  # the start distribution's sampling error, as the delta method has it
        sigma2 = sigma2 + (inputs.initial[None, :, None] * (U - inputs.totals[:, None]) ** 2).sum(1) / inputs.num_starts
    quadrature = z * sigma2.sqrt()
    return _clip(inputs, inputs.totals + sign[None] * torch.minimum(hoeffding, quadrature), sign)


def _hoeffding_part(inputs: BoundInputs, W_h: torch.Tensor, h: torch.Tensor,
                    delta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``([N, C], [N, C])``: the range ``R`` of ``y`` (:func:`_certificate_range`) and the fixed-policy
    certificates' Hoeffding width ``R rho . h`` (plus the estimated start distribution's), at their share of
    ``delta``."""
    span_v, R = _certificate_range(inputs, W_h)
    K = max(inputs.U.shape[-1] - 1, 1)
    start_term = 0.0
    if inputs.num_starts is not None:  # Hoeffding on beta^ . V_P (a fixed function), within the Hoeffding share
        start_term = span_v * math.sqrt(math.log(2 * K / (HOEFFDING_SHARE * delta / 2)) / (2 * inputs.num_starts))
    return R, R * (inputs.rho @ h)[:, None] + start_term


def _certificate_range(inputs: BoundInputs, W_h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``([N, C], [N, C])``: the bound on ``span(V_P)`` and the range ``R = span(r) + gamma span(V_P)`` of ``y``.

    ``span(V_P) <= span(U^) + 2 R max W`` with ``R = span_sig + gamma span(V_P)``, solved for ``span(V_P)`` and
    capped by the range the signals allow.
    """
    U, g = inputs.U, inputs.gamma
    N, _, C = U.shape
    span_sig = inputs.signal_span.double()[None]
    max_w = W_h.amax(1)[:, None]
    denom = 1 - 2 * g * max_w
    span_v = torch.where(denom > 0, (_span(U, inputs.terminal) + 2 * span_sig * max_w) / denom.clamp_min(1e-12),
                         inputs.span_cap[None].expand(N, C))
    span_v = torch.minimum(span_v, inputs.span_cap[None])
    return span_v, span_sig + g * span_v


def bernstein_bound(inputs: BoundInputs, W_h: torch.Tensor, h: torch.Tensor, var_pair: torch.Tensor,
                    delta: float, sign: torch.Tensor) -> torch.Tensor:
    """The fixed-policy certificate with the empirical Bernstein bound: ``[N, C]`` (module docstring, ``"bernstein"``).

    The smaller of the certificate's Hoeffding part (``delta / 4``) and the weighted empirical Bernstein
    bound (``3 delta / 4``, its two tails shared by the ``K`` constraints).

    Args:
        inputs, W_h, h, var_pair, delta, sign: as in :func:`certificate_bound`.

    Returns:
        ``[N, C]``: the pessimistic end of each estimate's confidence interval.

    Examples:
        One pair visited 100 times with one successor (no sample variance), occupancy 1, ``R = 1``: the width
        is the linear term alone, ``7 R L / (3 (n - 1))``, where that is below Hoeffding's.

        >>> f = dict(dtype=torch.float64)
        >>> inputs = BoundInputs(torch.zeros(1, 1, 2, **f), torch.zeros(1, 2, **f), torch.ones(1, 1, **f),
        ...                      torch.tensor([100.0], **f), torch.ones(2, **f), torch.full((2,), -10.0, **f),
        ...                      torch.full((2,), 10.0, **f), 0.0, None, torch.ones(1, **f), terminal=False)
        >>> h = certificate_radius(torch.tensor([100.0], **f), 2, 0.01)
        >>> b = bernstein_bound(inputs, h.reshape(1, 1), h, torch.zeros(1, 1, 2, **f), 0.01, torch.tensor([-1.0, 1.0], **f))
        >>> L = math.log(2 / (0.75 * 0.01))
        >>> round(float(b[0, 1]), 4), round(7 * L / (3 * 99), 4), round(float(h[0]), 4)
        (0.1317, 0.1317, 0.1828)
    """
    U, n = inputs.U, inputs.n_pair
    C = U.shape[-1]
    R, hoeffding = _hoeffding_part(inputs, W_h, h, delta)
    K = max(C - 1, 1)
    L = math.log(2 * K / ((1 - HOEFFDING_SHARE) * delta))  # two tails (the sum's, the variance's) per constraint
    visited = n > 0
    rho_v, n_v = inputs.rho[:, visited], n[visited]
    v = var_pair[visited].nan_to_num(0.0).clamp_min(0)
    v = torch.where(n_v[:, None, None] >= 2, v, R[None] ** 2 / 4)  # one visit: Popoviciu's bound, no sample variance
    sigma2 = torch.einsum("np,pnc->nc", rho_v ** 2, v / n_v[:, None, None])
    per_visit = (rho_v / (n_v - 1).clamp_min(1)[None]).amax(1, keepdim=True) if n_v.numel() else U.new_zeros(U.shape[0], 1)
    if inputs.num_starts is not None:  # the starts are one more "pair": weight 1, num_starts visits
        sigma2 = sigma2 + (inputs.initial[None, :, None] * (U - inputs.totals[:, None]) ** 2).sum(1) / inputs.num_starts
        per_visit = per_visit.clamp_min(1.0 / max(inputs.num_starts - 1, 1))
    bernstein = (2 * L * sigma2).sqrt() + 7 * R * per_visit * L / 3
    return _clip(inputs, inputs.totals + sign[None] * torch.minimum(hoeffding, bernstein), sign)


def certificate_radius(n_pair: torch.Tensor, num_signals: int, delta: float) -> torch.Tensor:
    """``[P]`` the certificate's Hoeffding radii (its share of ``delta``, union over pairs and constraints)."""
    P, K = n_pair.numel(), max(num_signals - 1, 1)
    return hoeffding_radius(n_pair.double(), math.log(2 * P * K / (HOEFFDING_SHARE * delta)))


def robust_radii(n_pair: torch.Tensor, num_states: int, num_signals: int,
                 delta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``([P], [P])``: half the L1 radius of each transition row and the signals' Hoeffding radius.

    ``delta`` is split in three: rows (union over pairs), signal means (over pairs and
    signals), and the start distribution.
    """
    P, d3 = n_pair.numel(), delta / 3
    n = n_pair.double()
    half_l1 = hoeffding_radius(n, (num_states + 1) * math.log(2) + math.log(P / d3))  # eps/2 = sqrt(./(2n))
    h_sig = hoeffding_radius(n, math.log(2 * P * num_signals / d3))
    return half_l1, h_sig


def robust_bound(inputs: BoundInputs, W_tr: torch.Tensor, W_sig: torch.Tensor, num_states: int,
                 delta: float, sign: torch.Tensor) -> torch.Tensor:
    """The bound valid for every policy at once: ``[N, C]`` (see the module docstring).

    Args:
        inputs: the evaluation's :class:`BoundInputs`.
        W_tr: ``[N, S]`` solution for the right-hand side ``sum_a pi eps / 2``.
        W_sig: ``[N, S]`` solution for ``sum_a pi h_sig``.
        num_states: S (the start distribution's outcomes).
        delta: the total error probability.
        sign: ``[C]`` :func:`pessimistic_direction`.
    """
    U, g = inputs.U, inputs.gamma
    N, S, C = U.shape
    span_sig = inputs.signal_span.double()[None]
    max_tr, max_sig = W_tr.amax(1)[:, None], W_sig.amax(1)[:, None]
    denom = 1 - g * max_tr
    span_u = torch.where(denom > 0, (_span(U) + span_sig * max_sig) / denom.clamp_min(1e-12),
                         inputs.span_cap[None].expand(N, C))
    span_u = torch.minimum(span_u, inputs.span_cap[None])
    start = inputs.U.new_zeros(N, C)
    if inputs.num_starts is not None:  # Weissman on beta^: an L1 ball of S outcomes, a third of delta
        half = min(1.0, math.sqrt((num_states * math.log(2) + math.log(3 / delta)) / (2 * inputs.num_starts)))
        start = half * span_u
    bonus = span_sig * (W_sig @ inputs.initial)[:, None] + g * span_u * (W_tr @ inputs.initial)[:, None]
    return _clip(inputs, inputs.totals + sign[None] * (bonus + start), sign)


def _clip(inputs: BoundInputs, bound: torch.Tensor, sign: torch.Tensor) -> torch.Tensor:
    """A bound past the attainable range says no more than the range's end: clip it there."""
    lo, hi = inputs.range_lo[None], inputs.range_hi[None]
    return torch.where(sign[None] > 0, torch.minimum(bound, hi), torch.maximum(bound, lo))
