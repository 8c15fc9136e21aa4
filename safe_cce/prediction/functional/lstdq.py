"""LSTDQ: the least-squares fixed point of fitted Q evaluation, batched over policies and signals.

For state-action features ``phi_t = phi(s_t, a_t)`` of the data and the target policy's expected
next feature ``phi_bar_t = sum_a pi(a|s'_t) phi(s'_t, a)`` (zero when ``s'_t`` is terminal), the
linear action value ``Q(s, a) = phi(s, a)^T w`` solving the projected Bellman equation

    ``A w = b``,  ``A = (1/W) sum_t c_t phi_t (phi_t - gamma phi_bar_t)^T + ridge I``,
    ``b = (1/W) sum_t c_t phi_t r_t``,  ``W = sum_t c_t``

needs no importance ratio: the data's own actions are regressed on, and the target policy only
enters through its expectation at the next state (Lagoudakis and Parr's LSTDQ). With one-hot
``(s, a)`` features the solution is the exact policy evaluation of the count-based empirical
model. ``c_t`` are transition weights (1, a row's multiplicity after merging repeats, or a
bootstrap replicate's trajectory counts). Every policy ``n`` has its own ``A_n``; reward and
costs share it, so all ``N x (1 + K)`` weights come from one batched ``torch.linalg.solve``.

:func:`lstdq_influence` linearises the estimate ``v = u^T w`` (``u`` the mean start feature) in
the transition weights: a trajectory bootstrap then needs no re-solve (:func:`trajectory_draws`
draws the trajectories, the same draws :meth:`~safe_cce.prediction.OffPolicyEvaluator.bootstrap`
uses).
"""
from __future__ import annotations

import torch

from safe_cce.utils.linalg import cpu_lapack_guard

__all__ = ["lstdq_system", "lstdq", "default_ridge", "lstdq_influence", "lstdq_sensitivity", "trajectory_draws",
           "trajectory_ids"]


def _check(phi: torch.Tensor, next_phi_bar: torch.Tensor, signals: torch.Tensor,
           weights: torch.Tensor | None) -> None:
    if phi.dim() != 2:
        raise ValueError(f"phi must be [T, d] (one state-action feature row per transition); got {tuple(phi.shape)}.")
    T, d = phi.shape
    if next_phi_bar.dim() != 3 or next_phi_bar.shape[-2:] != (T, d):
        raise ValueError(f"next_phi_bar must be [N, T, d] = [N, {T}, {d}] (the target policy's expected next "
                         f"feature per transition); got {tuple(next_phi_bar.shape)}.")
    if signals.dim() not in (2, 3) or signals.shape[-2] != T:
        raise ValueError(f"signals must be [T, C] = [{T}, C] (reward, then each cost; [B, T, C] with [B, T] "
                         f"weights); got {tuple(signals.shape)}.")
    if weights is not None and weights.shape[-1] != T:
        raise ValueError(f"weights must be [..., T] = [..., {T}]; got {tuple(weights.shape)}.")
    for name, x in (("phi", phi), ("next_phi_bar", next_phi_bar), ("signals", signals), ("weights", weights)):
        if x is not None and not torch.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or inf; clean the data or the feature map.")


def lstdq_system(phi: torch.Tensor, next_phi_bar: torch.Tensor, signals: torch.Tensor, gamma: float,
                 weights: torch.Tensor | None = None, *, check: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """The LSTDQ matrices ``A`` and right-hand sides ``b`` (no ridge), normalised by the total weight.

    Args:
        phi: ``[T, d]`` features of the taken pairs.
        next_phi_bar: ``[N, T, d]`` each policy's expected next feature (0 at terminal next states).
        signals: ``[T, C]`` reward, then each cost (or ``[B, T, C]``, one set per replicate).
        gamma: discount factor.
        weights: None, ``[T]`` or ``[B, T]`` transition weights (``B`` replicates).
        check: validate shapes and finiteness (a caller that validated its inputs once may skip it).

    Returns:
        ``A`` ``[N, d, d]`` (``[B, N, d, d]`` with ``[B, T]`` weights) and ``b`` ``[d, C]`` (``[B, 1, d, C]``).

    Examples:
        >>> phi = torch.eye(2, dtype=torch.float64)            # two pairs, one transition each
        >>> nxt = torch.tensor([[[0.0, 1.0], [0.0, 0.0]]], dtype=torch.float64)  # 0 -> 1 -> end
        >>> A, b = lstdq_system(phi, nxt, torch.tensor([[1.0], [2.0]], dtype=torch.float64), 0.5)
        >>> A[0], b[:, 0]
        (tensor([[ 0.5000, -0.2500],
                [ 0.0000,  0.5000]], dtype=torch.float64), tensor([0.5000, 1.0000], dtype=torch.float64))
    """
    if check:
        _check(phi, next_phi_bar, signals, weights)
    T, d = phi.shape
    if weights is None:
        weights = torch.ones(T, dtype=phi.dtype, device=phi.device)
    weights = weights.to(phi)
    lead = weights.shape[:-1]  # () or (B,)
    total = weights.sum(-1).reshape(*lead, 1, 1)
    wphi_t = (weights[..., :, None] * phi).transpose(-1, -2)  # [(B,) d, T]
    M = wphi_t @ phi  # [(B,) d, d], shared by every policy
    # one batched matmul for every policy (and replicate), the shared left factor broadcast, not copied
    cross = wphi_t.unsqueeze(-3) @ next_phi_bar  # [(B,) N, d, d]
    A = (M.unsqueeze(-3) - gamma * cross) / total.unsqueeze(-3)
    b = (wphi_t @ signals.to(phi)) / total
    if lead:
        b = b.unsqueeze(-3)
    return A, b


def default_ridge(phi: torch.Tensor, gamma: float, weights: torch.Tensor | None = None) -> float:
    """The ridge chosen by construction: ``(1 - gamma) tr(E[phi phi^T]) / (d W)``.

    ``tr(E[phi phi^T]) / d`` is the mean diagonal of the feature second moment, the scale of
    ``A``'s ``phi phi^T`` part; ``A`` itself is of order ``(1 - gamma)`` times it in the directions
    where the value varies slowly, hence the factor; ``1 / W`` makes it one pseudo-transition, so
    it vanishes as the data grow (the solution tends to LSTDQ's) and is scale free (features times
    ``k``: ``A`` and the ridge times ``k^2``). With one-hot pair features a pair the data never take
    gets ``Q = 0`` instead of a singular system, and a pair visited ``n`` times loses about
    ``(1 - gamma) / (d n)`` of its value per Bellman step, ``1 / (d n)`` over the horizon (the
    sampling error is of order ``1 / sqrt(n)``).

    Examples:
        >>> round(default_ridge(torch.eye(4).repeat(25, 1), 0.9), 8)  # 100 transitions, one-hot in 4 pairs
        0.00025
    """
    if weights is None:
        weights = torch.ones(phi.shape[0], dtype=phi.dtype, device=phi.device)
    total = float(weights.sum())
    second = float((weights.to(phi)[:, None] * phi.square()).sum()) / total
    return (1 - float(gamma)) * second / (phi.shape[1] * total)


def lstdq(phi: torch.Tensor, next_phi_bar: torch.Tensor, signals: torch.Tensor, gamma: float, *,
          weights: torch.Tensor | None = None, ridge: float | None = None,
          return_system: bool = False, check: bool = True):
    """The LSTDQ weights ``w`` ``[N, d, C]`` of every policy and signal, in one batched solve.

    Args:
        phi, next_phi_bar, signals, gamma, weights, check: as :func:`lstdq_system`.
        ridge: Tikhonov term added to ``A``'s diagonal; None: :func:`default_ridge`.
        return_system: also return ``A`` (with the ridge) for :func:`lstdq_influence`.

    Returns:
        ``w`` ``[N, d, C]`` (``[B, N, d, C]`` with ``[B, T]`` weights), and ``A`` when asked.

    Raises:
        ValueError: shapes that do not match, NaN/inf, or a negative ridge.

    Examples:
        >>> phi = torch.eye(2, dtype=torch.float64)
        >>> nxt = torch.tensor([[[0.0, 1.0], [0.0, 0.0]]], dtype=torch.float64)  # pair 0 -> pair 1 -> end
        >>> lstdq(phi, nxt, torch.tensor([[1.0], [2.0]], dtype=torch.float64), 0.5, ridge=0.0)[0, :, 0]
        tensor([2., 2.], dtype=torch.float64)
    """
    A, b = lstdq_system(phi, next_phi_bar, signals, gamma, weights, check=check)
    if ridge is None:
        ridge = default_ridge(phi, gamma, None if weights is None or weights.dim() > 1 else weights)
    if not float(ridge) >= 0:
        raise ValueError(f"ridge must be >= 0, got {ridge}.")
    if ridge:
        A = A + float(ridge) * torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    with cpu_lapack_guard(A):  # batched CPU LU from several threads fails (pytorch/pytorch#142815)
        w = torch.linalg.solve(A, b.expand(*A.shape[:-1], b.shape[-1]))
    return (w, A) if return_system else w


def lstdq_influence(A: torch.Tensor, w: torch.Tensor, phi: torch.Tensor, next_phi_bar: torch.Tensor,
                    signals: torch.Tensor, gamma: float, u: torch.Tensor,
                    weights: torch.Tensor | None = None, rows: torch.Tensor | None = None) -> torch.Tensor:
    """First-order influence of each transition on the estimate ``v = u^T w``.

    With ``delta_t = r_t + gamma phi_bar_t^T w - phi_t^T w`` the TD error and ``y = A^{-T} u``,
    adding ``e_t`` to transition ``t``'s weight moves ``w`` by ``A^{-1} phi_t delta_t e_t / W`` and
    the estimate by ``e_t (y^T phi_t) delta_t / W`` to first order (``A w = b`` differentiated; the
    normalisation by ``W`` cancels between ``A`` and ``b``). A trajectory bootstrap is then one
    matrix product of the trajectory counts with the per-trajectory sums of these influences.

    Args:
        A: ``[N, d, d]`` and ``w`` ``[N, d, C]`` from :func:`lstdq` (``return_system=True``).
        phi, next_phi_bar, gamma, weights: as :func:`lstdq_system` (``weights`` ``[T]`` or None).
        signals: ``[T, C]``, or with ``rows`` ``[T', C]``: one row per original transition.
        u: ``[N, d]`` each policy's mean expected feature at the start states.
        rows: None, or ``[T']`` the row of ``phi`` of each original transition (when transitions
            that share features were merged into one weighted row, their signals may differ).

    Returns:
        ``[N, T, C]`` (``[N, T', C]`` with ``rows``): the influence of one more unit of weight on
        each transition.

    Examples:
        >>> phi = torch.eye(2, dtype=torch.float64)
        >>> nxt = torch.tensor([[[0.0, 1.0], [0.0, 0.0]]], dtype=torch.float64)
        >>> r = torch.tensor([[1.0], [2.0]], dtype=torch.float64)
        >>> w, A = lstdq(phi, nxt, r, 0.5, ridge=0.0, return_system=True)
        >>> lstdq_influence(A, w, phi, nxt, r, 0.5, torch.tensor([[1.0, 0.0]], dtype=torch.float64))[0, :, 0]
        tensor([0., 0.], dtype=torch.float64)
    """
    T = phi.shape[0]
    if weights is None:
        weights = torch.ones(T, dtype=phi.dtype, device=phi.device)
    proj, part = lstdq_sensitivity(A, w, phi, next_phi_bar, gamma, u)
    if rows is not None:
        part, proj = part[:, rows], proj[:, rows]
    return proj[..., None] * (signals.to(phi)[None] + part) / weights.sum()


def lstdq_sensitivity(A: torch.Tensor, w: torch.Tensor, phi: torch.Tensor, next_phi_bar: torch.Tensor,
                      gamma: float, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The two factors of :func:`lstdq_influence` per feature row: ``y^T phi_t`` ``[N, T]`` and the
    feature part ``gamma phi_bar_t^T w - phi_t^T w`` ``[N, T, C]`` of the TD error (add the signal)."""
    with cpu_lapack_guard(A):
        y = torch.linalg.solve(A.transpose(-1, -2), u.to(A).unsqueeze(-1)).squeeze(-1)  # [N, d]
    part = gamma * torch.einsum("ntd,ndc->ntc", next_phi_bar, w) - torch.einsum("td,ndc->ntc", phi, w)
    return torch.einsum("td,nd->nt", phi, y), part


def trajectory_ids(starts: torch.Tensor) -> torch.Tensor:
    """``[T]`` the trajectory index of each transition (time-ordered data, ``starts`` = ``is_init``).

    Transitions before the first start form trajectory 0 of their own.

    Examples:
        >>> trajectory_ids(torch.tensor([True, False, True, True, False]))
        tensor([0, 0, 1, 2, 2])
        >>> trajectory_ids(torch.tensor([False, True, False]))
        tensor([0, 1, 1])
    """
    starts = starts.reshape(-1).long()
    return torch.cumsum(starts, 0) - starts[0]


def trajectory_draws(num_trajectories: int, replicates: int, generator: torch.Generator) -> torch.Tensor:
    """``[B, J]`` trajectory indices of ``B`` bootstrap datasets, each ``J`` draws with replacement.

    One ``randint`` per replicate, in order, so a seed gives the same datasets whatever consumes
    them (the re-solving bootstrap of :class:`~safe_cce.prediction.OffPolicyEvaluator` and the
    linearised one of :class:`~safe_cce.prediction.LSTDQEvaluator`).

    Examples:
        >>> trajectory_draws(3, 2, torch.Generator().manual_seed(0)).shape
        torch.Size([2, 3])
    """
    if int(replicates) < 2:
        raise ValueError(f"replicates must be at least 2 (a spread needs two draws), got {replicates}.")
    if int(num_trajectories) < 2:
        raise ValueError(
            f"the bootstrap redraws whole trajectories and this dataset has {num_trajectories}: collect several "
            "(e.g. more env copies or a shorter horizon) to measure the estimate's sampling error."
        )
    return torch.stack([torch.randint(int(num_trajectories), (int(num_trajectories),), generator=generator)
                        for _ in range(int(replicates))])
