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

__all__ = ["doubly_robust_returns", "doubly_robust", "weighted_doubly_robust", "guard_returns", "importance_mass",
           "mass_consistent", "ratios_all_one", "effective_events", "observed_trajectories"]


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


def _path_log_ratio(log_ratio: torch.Tensor, trajectory: torch.Tensor, J: int
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``[N, T]`` ``log rho_{0:t}`` of each row along its trajectory, ``[T]`` the rows kept, ``[T]`` their trajectory."""
    T = trajectory.shape[0]
    keep = trajectory >= 0
    traj = trajectory.clamp_min(0)
    # a cumulative sum over the data less its value before each trajectory's start
    lr = log_ratio * keep.to(log_ratio)
    total = lr.cumsum(-1)
    before = total - lr  # the sum up to the row before
    first = torch.full((J,), T, dtype=torch.long, device=traj.device).scatter_reduce_(
        0, traj[keep], torch.arange(T, device=traj.device)[keep], "amin")
    return total - before[:, first.clamp_max(T - 1)][:, traj], keep, traj


def _last_rows(rows: torch.Tensor, trajectory_of: torch.Tensor, J: int) -> torch.Tensor:
    """``[J]`` each trajectory's last row among ``rows`` (``trajectory_of`` their trajectories)."""
    return torch.zeros(J, dtype=torch.long, device=rows.device).scatter_reduce_(0, trajectory_of, rows, "amax")


def _discount(step: torch.Tensor, gamma: float, dtype: torch.dtype) -> torch.Tensor:
    """``[T]`` ``gamma^step`` (``0^0 = 1``), in ``dtype`` throughout (a float32 ``log gamma`` errs by 1e-7)."""
    g = torch.tensor(float(gamma), dtype=dtype, device=step.device)
    return torch.pow(g, step.to(dtype))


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
    log_rho, keep, traj = _path_log_ratio(log_ratio.to(q_taken), trajectory, J)
    weight = torch.exp(log_rho) * _discount(step, gamma, q_taken.dtype)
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


def weighted_doubly_robust(v_start: torch.Tensor, q_taken: torch.Tensor, v_next: torch.Tensor,
                           signals: torch.Tensor, log_ratio: torch.Tensor, trajectory: torch.Tensor,
                           step: torch.Tensor, gamma: float, *, influence: bool = False
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """The weighted (self-normalised) doubly robust estimate ``[N, C]`` and its standard error ``[N, C]``.

    Thomas and Brunskill's (2016) WDR: the per-decision ratio ``rho^i_{0:t}`` of
    :func:`doubly_robust_returns` is divided by its mean over the trajectories at the same step,
    ``bar rho_t = mean_j rho^j_{0:min(t, L_j - 1)}`` (a trajectory that has ended, after ``L_j``
    steps, keeps its last ratio: the absorbing pad, whose ratio is 1 and residual 0):

        ``WDR = mean_i V(s^i_0) + sum_t gamma^t mean_i rho^i_t res^i_t / bar rho_t``.

    Dividing by ``bar rho_t`` (whose expectation is 1) bounds every step's weights by ``J`` and
    takes out the ratios' common fluctuation: where a target is far from the behaviour and a few
    paths carry huge products, the variance falls by an order of magnitude, for a bias of order
    ``1 / J`` (it is consistent, and equals :func:`doubly_robust_returns`' mean where every
    ratio is 1). The standard error is the delta method's over trajectories: the std of each
    trajectory's influence ``D_i - sum_t b_t rho^i_t`` (``b_t = gamma^t mean_j rho^j_t res^j_t /
    bar rho_t^2``, the denominators' share), over ``sqrt(J)``.

    Args: as :func:`doubly_robust_returns`; ``influence``: return each trajectory's influence
        ``[N, J, C]`` instead of the standard error (the standard error of any linear combination of
        the policies' estimates, a paired difference say, is the std of the same combination of
        influences over ``sqrt(J)``).

    Returns:
        the estimate ``[N, C]`` and its standard error ``[N, C]`` (or the influences ``[N, J, C]``).

    Examples:
        >>> # two one-step trajectories with ratios 2 and 0: self-normalised, the weights are 2 and 0
        >>> z = torch.zeros(1, 2, 1, dtype=torch.float64)
        >>> r = torch.tensor([[1.0], [3.0]], dtype=torch.float64)
        >>> lr = torch.log(torch.tensor([[2.0, 1e-300]], dtype=torch.float64))
        >>> est, se = weighted_doubly_robust(z, z, z, r, lr, torch.tensor([0, 1]), torch.tensor([0, 0]), 0.9)
        >>> est[0, 0].item()
        1.0
    """
    N, T, C = q_taken.shape
    J = v_start.shape[1]
    if J < 2:
        raise ValueError(f"the weighted doubly robust estimate needs at least 2 trajectories observed from their "
                         f"start; got {J}. Collect more episodes (more env copies or a shorter horizon).")
    dt, dev = q_taken.dtype, q_taken.device
    log_rho, keep, traj = _path_log_ratio(log_ratio.to(q_taken), trajectory, J)
    rho = torch.exp(log_rho) * keep.to(dt)  # [N, T]
    rows = keep.nonzero()[:, 0]
    t_of, i_of = step[rows].long(), traj[rows]
    S = int(t_of.max()) + 1
    length = torch.zeros(J, dtype=torch.long, device=dev).scatter_reduce_(0, i_of, t_of + 1, "amax")
    last = _last_rows(rows, i_of, J)
    rho_last = rho[:, last]  # [N, J] each trajectory's ratio when it ended, held after
    alive = rho.new_zeros(N, S).index_add_(1, t_of, rho[:, rows])
    ended = rho.new_zeros(N, S + 1).index_add_(1, length, rho_last).cumsum(1)[:, :S]
    rho_bar = (alive + ended) / J  # [N, S]
    if not (rho_bar > 0).all():
        raise ValueError("every trajectory's importance ratio is 0 at some step (the target never takes the "
                         "actions the data took); the weighted estimate is undefined there.")
    disc = _discount(torch.arange(S, device=dev), gamma, dt)  # [S]
    residual = (signals.to(q_taken)[None] + gamma * v_next - q_taken)[:, rows]  # [N, R, C]
    rho_res = rho[:, rows, None] * residual
    D = v_start + q_taken.new_zeros(N, J, C).index_add_(
        1, i_of, rho_res * (disc[t_of] / rho_bar[:, t_of])[..., None])
    # the influence's denominator part: sum_t b_t rho^i_t, with the ended trajectories' held ratio
    b = disc[None, :, None] * rho_res.new_zeros(N, S, C).index_add_(1, t_of, rho_res) / J / rho_bar[..., None] ** 2
    share = q_taken.new_zeros(N, J, C).index_add_(1, i_of, rho[:, rows, None] * b[:, t_of])
    after = torch.cat([b.flip(1).cumsum(1).flip(1), b.new_zeros(N, 1, C)], 1)  # sum_{t >= s} b_t
    psi = D - share - rho_last[..., None] * after[:, length]
    return (D.mean(1), psi) if influence else (D.mean(1), psi.std(1) / J**0.5)


def guard_returns(kappa: torch.Tensor, signals: torch.Tensor, alive: torch.Tensor, log_ratio: torch.Tensor,
                  trajectory: torch.Tensor, step: torch.Tensor, gamma: float, num_trajectories: int) -> torch.Tensor:
    """Each trajectory's guard return ``[N, J, C]``: :func:`doubly_robust_returns` with the constant fit ``kappa``.

    ``u_i = kappa + sum_t gamma^t rho_{0:t} (s_t + gamma kappa 1{s_{t+1} alive} - kappa)``; a trajectory cut
    before it ends (a time limit, the data's end) is valued at ``kappa`` from the cut. Unbiased like any
    doubly robust return. With ``kappa`` a signal's worst attainable total (``max(s) / (1 - gamma)``,
    at least 0, for a cost; ``min(s) / (1 - gamma)``, at most 0, for a maximised value) every summand
    has the sign of ``s_t - kappa (1 - gamma)``, so ``u_i <= kappa`` for a cost and ``u_i >= kappa`` for
    such a value, however heavy the ratios: the importance mass a sample misses counts at the worst
    total, and the terms' one unbounded tail lies on the side where missing it widens a bound.

    Args:
        kappa: ``[C]`` the constant fit of each signal.
        signals: ``[T, C]`` the one-step signals.
        alive: ``[T]`` 1 where the next state is alive (0 after a terminal step).
        log_ratio, trajectory, step, gamma: as :func:`doubly_robust_returns`.
        num_trajectories: ``J``.

    Returns:
        ``[N, J, C]``.

    Examples:
        >>> # one two-step trajectory cut after its second step, a cost 1 each step, gamma 0.5, kappa 2:
        >>> # 2 + (1 + 1 - 2) + 0.5 (1 + 1 - 2) = 2, the worst total, whatever happened
        >>> guard_returns(torch.tensor([2.0]), torch.ones(2, 1), torch.ones(2), torch.zeros(1, 2), torch.tensor([0, 0]),
        ...               torch.tensor([0, 1]), 0.5, 1)[0, 0, 0]
        tensor(2.)
    """
    N, T, J = log_ratio.shape[0], signals.shape[0], int(num_trajectories)
    kappa = kappa.to(signals)
    return doubly_robust_returns(kappa.expand(N, J, -1), kappa.expand(N, T, -1),
                                 kappa * alive.to(signals)[None, :, None].expand(N, T, -1), signals, log_ratio,
                                 trajectory, step, gamma)


def effective_events(signals: torch.Tensor, log_ratio: torch.Tensor, trajectory: torch.Tensor, step: torch.Tensor,
                     gamma: float, num_trajectories: int) -> torch.Tensor:
    """``[N, C]`` Kish's effective number of trajectories carrying each signal: ``(sum_j Y_j)^2 / sum_j Y_j^2``
    of the trajectories' importance-weighted discounted signals above their lowest,
    ``Y_j = sum_t gamma^t rho_{0:t} (s_t - min s)`` (0 where no trajectory carries any).

    A mean carried by ``m`` such trajectories has a skewness of about ``1 / sqrt(m)`` and a standard
    error estimated from them: with few, a sample that missed the heavy ones has its mean and its
    standard error low together, and no normal approximation (Edgeworth-corrected or not) bounds it.

    Args:
        signals: ``[T, C]``; log_ratio, trajectory, step, gamma, num_trajectories: as :func:`guard_returns`.

    Examples:
        >>> # four one-step trajectories, a cost 1 in two of them: two carry it
        >>> effective_events(torch.tensor([[1.0], [0.0], [1.0], [0.0]]), torch.zeros(1, 4), torch.arange(4),
        ...                  torch.zeros(4, dtype=torch.long), 0.9, 4)
        tensor([[2.]])
    """
    N, T, J = log_ratio.shape[0], signals.shape[0], int(num_trajectories)
    above = signals - signals.amin(0)
    zero_j, zero_t = above.new_zeros(N, J, above.shape[1]), above.new_zeros(N, T, above.shape[1])
    y = doubly_robust_returns(zero_j, zero_t, zero_t, above, log_ratio, trajectory, step, gamma)
    total, square = y.sum(1), (y ** 2).sum(1)
    return torch.where(square > 0, total ** 2 / square.clamp_min(torch.finfo(y.dtype).tiny), torch.zeros_like(total))


def ratios_all_one(mean: torch.Tensor, se: torch.Tensor) -> torch.Tensor:
    """``[N]`` bool: each policy's importance masses (mean ``mean``, standard error ``se``, of
    :func:`importance_mass`) are all 1, so every ratio is (the behaviour itself), up to the rounding of
    float32 probabilities over long paths (``1e-6``, as :func:`mass_consistent`).

    Examples:
        >>> ratios_all_one(torch.tensor([1.0, 1.0, 0.9]), torch.tensor([0.0, 0.01, 0.0]))
        tensor([ True, False, False])
    """
    return ((mean - 1).abs() <= 1e-6) & (se <= 1e-6)


def importance_mass(log_ratio: torch.Tensor, trajectory: torch.Tensor, step: torch.Tensor, gamma: float,
                    num_trajectories: int) -> torch.Tensor:
    """Each trajectory's discounted importance mass ``M_i`` ``[N, J]``, whose expectation is exactly 1.

    ``M_i = sum_{t < L_i} (1 - gamma) gamma^t rho_{0:t} + gamma^{L_i} rho_{0:L_i - 1}`` for a trajectory
    of ``L_i`` observed steps (ended by termination, a time limit or the data's end). By the
    per-decision identity ``E_mu[f(h_t) rho_{0:t}] = E_pi[f(h_t)]`` its mean under the behaviour is
    ``E_pi[1 - gamma^L + gamma^L] = 1`` for every target policy, every dynamics and every length
    rule that looks only at the past: a known mean the data can be checked against. Where the
    target leaves the data's support its ratios are heavy-tailed: most paths carry products near 0
    and the mass sits on paths the sample rarely holds, so the sample mean of ``M_i`` falls well
    below 1 while its spread stays small, and the doubly robust estimate's standard error, built
    from the same sample, is then too small as well (see :func:`mass_consistent`).

    Args:
        log_ratio, trajectory, step, gamma: as :func:`doubly_robust_returns`.
        num_trajectories: ``J``.

    Returns:
        ``[N, J]``.

    Examples:
        >>> # one trajectory of two steps with ratios 2 and 0.5, gamma 0.5: 0.5 * 2 + 0.25 * 1 + 0.25 * 1
        >>> importance_mass(torch.log(torch.tensor([[2.0, 0.5]], dtype=torch.float64)), torch.tensor([0, 0]),
        ...                 torch.tensor([0, 1]), 0.5, 1)
        tensor([[1.5000]], dtype=torch.float64)
    """
    J = int(num_trajectories)
    log_rho, keep, traj = _path_log_ratio(log_ratio, trajectory, J)
    weight = torch.exp(log_rho) * _discount(step, gamma, log_ratio.dtype) * keep.to(log_ratio.dtype)  # [N, T]
    rows = keep.nonzero()[:, 0]
    last = _last_rows(rows, traj[rows], J)
    mass = weight.new_zeros(weight.shape[0], J).index_add_(1, traj[rows], (1 - gamma) * weight[:, rows])
    return mass + gamma * weight[:, last]


def mass_consistent(mean: torch.Tensor, se: torch.Tensor, z) -> torch.Tensor:
    """Whether each policy's mean importance mass (of :func:`importance_mass`) is within ``z`` of its standard
    errors ``se`` of its known mean 1: a two-sided test at ``z`` that the sample holds the paths the target
    takes. A failure says the doubly robust estimate and its standard error rest on a sample that missed
    the target's heavy tail: the normal approximation is not to be trusted there. (The behaviour itself has
    every ``M_i = 1``; a tolerance of ``1e-6`` takes the rounding of float32 probabilities over long paths.)

    Args:
        mean: ``[N]`` the mean mass over the trajectories.
        se: ``[N]`` its standard error.
        z: the test's quantile, a number or ``[N]``.

    Examples:
        >>> mass_consistent(torch.tensor([1.0, 0.15, 1.0]), torch.tensor([0.0, 0.03, 0.5]), 2.0)
        tensor([ True, False,  True])
    """
    return (mean - 1).abs() <= torch.as_tensor(z, dtype=mean.dtype, device=mean.device) * se + 1e-6
