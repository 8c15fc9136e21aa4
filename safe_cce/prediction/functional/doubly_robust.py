"""The per-decision doubly robust correction of a fitted action value, batched over policies and signals.

For trajectories ``i`` drawn from the start distribution under the behaviour ``mu`` and a fitted
action value ``Q`` with ``V(s) = sum_a pi(a|s) Q(s, a)`` (0 after a terminal step), each
trajectory's doubly robust return (Jiang and Li 2016, Thomas and Brunskill 2016) is

    ``D_i = V(s_0) + sum_t gamma^t rho_{0:t} (r_t + gamma V(s_{t+1}) - Q(s_t, a_t))``,
    ``rho_{0:t} = prod_{k <= t} pi(a_k|s_k) / mu(a_k|s_k)``.

Its mean over trajectories is unbiased for the target policy's value whatever ``Q`` is: each
correction term has conditional mean ``E_pi[r_t + gamma V(s_{t+1})] - E_pi[Q(s_t, .)]`` weighted
by the chance of the path under ``pi``, and the sum telescopes to the true value minus ``V(s_0)``.
``Q`` only sets the variance (the better the fit, the smaller the residuals the ratios weigh);
with ``Q = 0`` it is per-decision importance sampling. A trajectory cut before it ends (the
data's end, a time limit) stops its sum at the cut with ``gamma V(s_cut)``: its bias is
``gamma^H`` times the fit's error there, weighted by the path's ratio. The standard error is that
of a mean of independent trajectories, ``sd(D_i) / sqrt(n)`` (the trajectory bootstrap's
large-replicate limit; the fit's own sampling error enters to second order only, since the
estimate is unbiased for every ``Q``).
"""
from __future__ import annotations

import torch

__all__ = ["doubly_robust_returns", "doubly_robust", "observed_trajectories"]


def observed_trajectories(is_init: torch.Tensor, segment_start: torch.Tensor | None = None
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """``[T]`` each row's trajectory (``0..J-1``, the ``J`` starts in order) and ``[T]`` its step since the start.

    Time-ordered rows; a trajectory runs from its start (``is_init``) to the next start or cut
    (``segment_start``). Rows of a segment that opens at a cut, or before the first start, belong
    to no trajectory observed from its start: ``-1`` (their ratios' past is not in the data).

    Examples:
        >>> observed_trajectories(torch.tensor([True, False, False, True, False]),
        ...                       torch.tensor([False, False, True, False, False]))
        (tensor([ 0,  0, -1,  1,  1]), tensor([0, 1, 0, 0, 1]))
    """
    is_init = is_init.reshape(-1).bool()
    opens = is_init.clone()
    if segment_start is not None:
        opens |= segment_start.reshape(-1).bool()
    opens[0] = True
    T = is_init.shape[0]
    segment = opens.long().cumsum(0) - 1
    first = torch.nonzero(opens).squeeze(-1)  # each segment's first row
    step = torch.arange(T) - first[segment]
    start_no = is_init.long().cumsum(0) - 1  # the index of the latest start
    trajectory = torch.where(is_init[first][segment], start_no, torch.full_like(start_no, -1))
    return trajectory, step


def doubly_robust_returns(v_start: torch.Tensor, q_taken: torch.Tensor, v_next: torch.Tensor,
                          signals: torch.Tensor, log_ratio: torch.Tensor, trajectory: torch.Tensor,
                          step: torch.Tensor, gamma: float) -> torch.Tensor:
    """Each trajectory's doubly robust return ``D_i`` ``[N, J, C]``.

    Args:
        v_start: ``[N, J, C]`` the fitted value ``V(s_0)`` at each trajectory's start.
        q_taken: ``[N, T, C]`` the fitted ``Q(s_t, a_t)`` of each transition.
        v_next: ``[N, T, C]`` the fitted ``V(s_{t+1})`` (0 where the step terminated).
        signals: ``[T, C]`` the one-step signals (reward, then each cost).
        log_ratio: ``[N, T]`` ``log pi(a_t|s_t) - log mu(a_t|s_t)``.
        trajectory: ``[T]`` the trajectory ``0..J-1`` of each transition, or ``-1`` for rows that
            belong to none observed from its start (they do not enter).
        step: ``[T]`` each transition's time since its trajectory's start (0 at the start).
        gamma: discount factor.

    Returns:
        ``[N, J, C]``; their mean over ``J`` is the estimate.

    Examples:
        >>> # one trajectory of two steps, the fit Q = 0: per-decision importance sampling
        >>> z = torch.zeros(1, 2, 1, dtype=torch.float64)
        >>> r = torch.tensor([[1.0], [1.0]], dtype=torch.float64)
        >>> lr = torch.log(torch.tensor([[2.0, 0.5]], dtype=torch.float64))
        >>> doubly_robust_returns(torch.zeros(1, 1, 1, dtype=torch.float64), z, z, r, lr,
        ...                       torch.tensor([0, 0]), torch.tensor([0, 1]), 0.5)[0, 0, 0]
        tensor(2.5000, dtype=torch.float64)
    """
    N, T, C = q_taken.shape
    J = v_start.shape[1]
    keep = trajectory >= 0
    traj = trajectory.clamp_min(0)
    # rho_{0:t} in logs: a cumulative sum over the data less its value before each trajectory's start
    lr = log_ratio.to(q_taken) * keep.to(q_taken)
    total = lr.cumsum(-1)
    before = total - lr  # the sum up to the row before
    first = torch.full((J,), T, dtype=torch.long, device=traj.device).scatter_reduce_(
        0, traj[keep], torch.arange(T, device=traj.device)[keep], "amin")
    log_rho = total - before[:, first.clamp_max(T - 1)][:, traj]
    weight = torch.exp(log_rho + step.to(q_taken) * torch.log(torch.as_tensor(float(gamma)).to(q_taken))) \
        if gamma > 0 else torch.exp(log_rho) * (step == 0).to(q_taken)
    residual = signals.to(q_taken)[None] + gamma * v_next - q_taken  # [N, T, C]
    terms = (weight * keep.to(q_taken))[..., None] * residual
    return v_start + q_taken.new_zeros(N, J, C).index_add_(1, traj, terms)


def doubly_robust(returns: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The estimate ``[N, C]`` and its standard error ``[N, C]`` from :func:`doubly_robust_returns`.

    Examples:
        >>> est, se = doubly_robust(torch.tensor([[[1.0], [3.0]]]))
        >>> est[0, 0].item(), round(se[0, 0].item(), 4)
        (2.0, 1.0)
    """
    J = returns.shape[-2]
    if J < 2:
        raise ValueError(f"the doubly robust standard error needs at least 2 trajectories observed from their start; "
                         f"got {J}. Collect more episodes (more env copies or a shorter horizon).")
    return returns.mean(-2), returns.std(-2) / J**0.5
