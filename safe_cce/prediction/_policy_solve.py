"""Batched solves of N policy-evaluation systems that share one sparsity pattern.

Each system is ``M_n = diag(d_n) - gamma * W_n`` over S states, where ``W_n`` has the same
nonzero positions ``(rows[e], cols[e])`` for every policy and its own values ``vals[n, e]``.
Tabular models visited by short-range dynamics (the chain walk, the threshold MDP) have a few
successors per state, so one sparse LU of the block-diagonal matrix of all N systems (SuperLU,
no fill-in across blocks) is 10-20x faster than N dense LUs; dense random MDPs are the other way
round, so :func:`solve_policy_systems` picks by density.
"""
from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from safe_cce._linalg import cpu_lapack_guard

__all__ = ["solve_policy_systems", "SPARSE_DENSITY"]

# nonzeros / S^2 below which the block-diagonal sparse LU wins (measured: chain walk, 0.7%: 0.06 s vs
# 0.7-1.0 s dense for 200 policies; random MDP, ~50%: 1.3 s sparse vs 0.25 s dense)
SPARSE_DENSITY = 0.05

Solver = Literal["auto", "dense", "sparse"]


def solve_policy_systems(
    diag: torch.Tensor,
    rows: torch.Tensor,
    cols: torch.Tensor,
    vals: torch.Tensor,
    gamma: float,
    rhs: torch.Tensor,
    adjoint_rhs: torch.Tensor | None = None,
    *,
    solver: Solver = "auto",
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Solve ``M_n U_n = rhs_n`` (and optionally ``M_n^T d_n = adjoint_rhs_n``) for all n.

    Args:
        diag: ``[N, S]`` diagonal ``d_n``.
        rows, cols: ``[E]`` positions of the off-diagonal part (duplicates add up).
        vals: ``[N, E]`` values of ``W_n`` at those positions.
        gamma: the discount multiplying ``W_n``.
        rhs: ``[N, S, C]`` right-hand sides.
        adjoint_rhs: ``[N, S]`` right-hand sides of the transposed systems, or None.
        solver: ``"dense"`` (batched LAPACK LU), ``"sparse"`` (SuperLU of the block-diagonal
            matrix, CPU), or ``"auto"`` (sparse on the CPU when ``E / S^2`` is below
            :data:`SPARSE_DENSITY`).

    Returns:
        ``U [N, S, C]`` and ``d [N, S]`` (None without ``adjoint_rhs``), in ``rhs``'s dtype.
    """
    N, S = diag.shape
    if solver == "auto":
        solver = "sparse" if diag.device.type == "cpu" and rows.numel() < SPARSE_DENSITY * S * S else "dense"
    if solver == "sparse":
        return _sparse(diag, rows, cols, vals, gamma, rhs, adjoint_rhs)
    if solver != "dense":
        raise ValueError(f"solver must be 'auto', 'dense' or 'sparse', got {solver!r}.")
    M = torch.diag_embed(diag)
    n = torch.arange(N, device=diag.device).repeat_interleave(rows.numel())
    M.index_put_((n, rows.repeat(N), cols.repeat(N)), -gamma * vals.reshape(-1), accumulate=True)
    with cpu_lapack_guard(M):
        LU, pivots = torch.linalg.lu_factor(M)
        U = torch.linalg.lu_solve(LU, pivots, rhs)
        d = None if adjoint_rhs is None else torch.linalg.lu_solve(LU, pivots, adjoint_rhs[..., None], adjoint=True)[..., 0]
    return U, d


def _sparse(diag, rows, cols, vals, gamma, rhs, adjoint_rhs):
    from scipy import sparse
    from scipy.sparse.linalg import splu

    N, S = diag.shape
    offset = (np.arange(N) * S)[:, None]
    r = np.concatenate([(rows.cpu().numpy()[None] + offset).ravel(), np.arange(N * S)])
    c = np.concatenate([(cols.cpu().numpy()[None] + offset).ravel(), np.arange(N * S)])
    v = np.concatenate([(-gamma * vals).reshape(-1).cpu().double().numpy(), diag.reshape(-1).cpu().double().numpy()])
    M = sparse.csc_matrix((v, (r, c)), shape=(N * S, N * S))
    lu = splu(M)
    U = lu.solve(rhs.reshape(N * S, -1).cpu().double().numpy())
    U = torch.from_numpy(U).reshape(rhs.shape).to(rhs)
    if adjoint_rhs is None:
        return U, None
    d = lu.solve(adjoint_rhs.reshape(N * S, 1).cpu().double().numpy(), trans="T")
    return U, torch.from_numpy(d).reshape(N, S).to(rhs)
