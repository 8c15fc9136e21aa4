"""A naive per-policy numpy ETD(lambda): the reference the prediction speed goals are measured against.

The paper's recursion (interest 1) written directly, one policy and one step at a time, with no
batching over policies (the reward and the costs share the trace, as in the paper, and are
updated together as the columns of ``w [m, C]``):

    F_t = eta_{t-1} gamma F_{t-1} + 1 (F = 1 at a trajectory start),  M_t = lam + (1 - lam) F_t
    b_t = eta_t (gamma lam b_{t-1} + M_t phi_t),   delta_t = r_t + gamma w^T phi_{t+1} - w^T phi_t
    w <- w + alpha delta_t b_t

Examples:
    >>> import numpy as np
    >>> phi = np.eye(2)[[0, 1, 0]]; nphi = np.eye(2)[[1, 0, 1]]
    >>> numpy_etd(phi, nphi, np.ones((3, 1)), np.ones(3), 0.5, lam=0.0, step_size=0.1).shape
    (2, 1)
"""
from __future__ import annotations

import numpy as np

__all__ = ["numpy_etd"]


def numpy_etd(
    phi: np.ndarray,
    next_phi: np.ndarray,
    signals: np.ndarray,
    eta: np.ndarray,
    gamma: float,
    *,
    lam: float = 0.1,
    step_size: float = 0.01,
    starts: np.ndarray | None = None,
) -> np.ndarray:
    """Incremental ETD(lambda) of one target policy.

    Args:
        phi, next_phi: ``[T, m]`` features of ``s_t`` and ``s_{t+1}``.
        signals: ``[T, C]`` reward and costs.
        eta: ``[T]`` importance ratios of the policy.
        gamma, lam, step_size: as in :func:`safe_cce.prediction.emphatic_td` (constant step size).
        starts: optional bool ``[T]``, True where a trajectory begins.

    Returns:
        ``w [m, C]``.
    """
    T, m = phi.shape
    w = np.zeros((m, signals.shape[1]))
    b = np.zeros(m)
    F = 1.0
    for t in range(T):
        if t == 0 or (starts is not None and starts[t]):
            F, b = 1.0, np.zeros(m)
        else:
            F = eta[t - 1] * gamma * F + 1.0
        M = lam + (1.0 - lam) * F
        b = eta[t] * (gamma * lam * b + M * phi[t])
        delta = signals[t] + gamma * (next_phi[t] @ w) - phi[t] @ w
        w += step_size * np.outer(b, delta)
    return w
