"""Model-based solvers for finite CMDPs: value iteration and Altman's occupation-measure LP.

``value_iteration`` gives the unconstrained optimum of any one-step signal (the paper's MDPT
baseline on the reward, MDPT_MinConstr / MDPT_MaxConstr on a cost). ``solve_cmdp_lp`` gives
the exact constrained optimum, the reference the learned policies should approach.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, fields
from typing import Any, Sequence

import numpy as np
import torch
from scipy import sparse
from scipy.optimize import linprog

from safe_cce.cmdp.model import CMDPModel
from safe_cce.cmdp.exact import resolve_initial

__all__ = [
    "ValueIterationResult",
    "value_iteration",
    "LPResult",
    "solve_cmdp_lp",
    "policy_from_occupation",
]


class _KeyAccess:
    """Mixin: ``result["policy"]`` as well as ``result.policy``, like a TensorDict."""

    def __getitem__(self, key: str) -> Any:
        if not isinstance(key, str) or key not in self.keys():
            raise KeyError(key)
        return getattr(self, key)

    def keys(self) -> list[str]:
        return [f.name for f in fields(self)]  # type: ignore[arg-type]


@dataclass(frozen=True)
class ValueIterationResult(_KeyAccess):
    """Output of :func:`value_iteration`.

    Attributes:
        policy: ``[S, A]`` greedy deterministic policy (one-hot rows, float64).
        state_value: ``[S]`` optimal values of the signal.
        q: ``[S, A]`` optimal action values.
        value: scalar tensor, ``beta^T state_value`` under ``model.initial``.
        iterations: number of Bellman backups performed.
        converged: whether the stopping test was met before ``max_iter``.
    """

    policy: torch.Tensor
    state_value: torch.Tensor
    q: torch.Tensor
    value: torch.Tensor
    iterations: int
    converged: bool


def value_iteration(
    model: CMDPModel,
    signal: torch.Tensor | None = None,
    *,
    maximize: bool | None = None,
    tol: float = 1e-10,
    max_iter: int = 100_000,
) -> ValueIterationResult:
    """Optimal values and a greedy deterministic policy for one signal, by value iteration.

    Each backup ``Q = signal + gamma P V``, ``V = max_a Q`` (or ``min_a``) is one tensor op
    over all states and actions. It stops when ``||V_{n+1} - V_n||_inf <= tol (1 - gamma) / gamma``,
    which bounds the distance to the optimal values by ``tol``.

    Args:
        model: the finite CMDP.
        signal: ``[S, A]`` one-step signal; defaults to ``model.reward``. Pass
            ``model.cost[..., k]`` for the policies minimising / maximising constraint ``k``.
        maximize: maximise (True) or minimise (False); defaults to ``model.maximize``.
        tol: accuracy of the returned state values (sup norm).
        max_iter: cap on backups; a ``RuntimeWarning`` is issued if it is reached.

    Returns:
        :class:`ValueIterationResult` with ``policy``, ``state_value``, ``q``, ``value``,
        ``iterations``, ``converged`` (also readable as ``result["policy"]`` etc.).

    Examples:
        >>> P = torch.eye(2).expand(2, 2, 2).clone()  # action a moves to state a
        >>> m = CMDPModel(P, torch.tensor([[0.0, 0.0], [1.0, 1.0]]), torch.zeros(2, 2, 1),
        ...               torch.tensor([1.0, 0.0]), 0.5)
        >>> vi = value_iteration(m)
        >>> vi.policy[0].tolist(), round(vi.value.item(), 6)
        ([0.0, 1.0], 1.0)
    """
    S, A = model.num_states, model.num_actions
    if maximize is None:
        maximize = model.maximize
    if signal is None:
        signal = model.reward
    if not isinstance(signal, torch.Tensor) or tuple(signal.shape) != (S, A):
        shape = tuple(signal.shape) if isinstance(signal, torch.Tensor) else type(signal).__name__
        raise ValueError(f"signal must be an [S, A] = [{S}, {A}] tensor, got {shape}; for constraint k pass model.cost[..., k].")
    if not torch.isfinite(signal).all():
        raise ValueError("signal contains NaN or inf.")
    if not tol > 0 or max_iter < 1:
        raise ValueError(f"need tol > 0 and max_iter >= 1, got tol={tol}, max_iter={max_iter}.")

    dtype = torch.float64
    P = model.transition.to(dtype)
    r = signal.to(device=P.device, dtype=dtype)
    gamma = model.gamma
    # gamma = 0 converges in one backup; guard the division.
    stop = tol * (1.0 - gamma) / gamma if gamma > 0 else math.inf
    reduce = (lambda q: q.amax(-1)) if maximize else (lambda q: q.amin(-1))

    V = torch.zeros(S, dtype=dtype, device=P.device)
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        V_new = reduce(r + gamma * (P @ V))
        delta = (V_new - V).abs().max().item()
        V = V_new
        if delta <= stop:
            converged = True
            break
    if not converged:
        warnings.warn(
            f"value_iteration did not reach tol={tol} in {max_iter} backups (last change {delta:.3g}).",
            RuntimeWarning,
            stacklevel=2,
        )
    Q = r + gamma * (P @ V)
    best = Q.argmax(-1) if maximize else Q.argmin(-1)
    policy = torch.nn.functional.one_hot(best, A).to(dtype)
    value = model.initial.to(dtype) @ V
    return ValueIterationResult(policy=policy, state_value=V, q=Q, value=value, iterations=it, converged=converged)


@dataclass(frozen=True)
class LPResult(_KeyAccess):
    """Output of :func:`solve_cmdp_lp`.

    Attributes:
        status: ``"optimal"``, ``"infeasible"``, ``"unbounded"`` or ``"error"``.
        feasible: True when a feasible (hence optimal) occupation measure was found.
        value: optimal objective ``sum rho * reward`` in the user's sign; ``nan`` if not feasible.
        constraint: ``[K]`` constraint returns ``sum rho * cost_k`` at the optimum (all K,
            including those with an infinite threshold); None if not feasible.
        policy: ``[S, A]`` randomized optimal policy ``rho(s,a) / sum_a rho(s,a)``, uniform in
            states the policy never visits; None if not feasible.
        occupation: ``[S, A]`` optimal discounted occupation measure; None if not feasible.
        message: the solver's message.
        multipliers: ``[K]`` non-negative Lagrange multipliers ``|d value / d alpha_k|`` from
            the LP duals (0 for inactive or unconstrained rows); None if not feasible.
    """

    status: str
    feasible: bool
    value: float
    constraint: torch.Tensor | None
    policy: torch.Tensor | None
    occupation: torch.Tensor | None
    message: str
    multipliers: torch.Tensor | None = None


def policy_from_occupation(occupation: torch.Tensor, *, atol: float = 1e-12) -> torch.Tensor:
    """Policy ``pi(a|s) = rho(s,a) / sum_a rho(s,a)``; uniform where a state has no occupation.

    Args:
        occupation: ``[..., S, A]`` non-negative occupation measure (tiny negative solver
            round-off is clipped to 0).
        atol: state occupation at or below which the state counts as unvisited.

    Returns:
        ``[..., S, A]`` policy table whose rows sum to 1.

    Examples:
        >>> policy_from_occupation(torch.tensor([[1.0, 3.0], [0.0, 0.0]])).tolist()
        [[0.25, 0.75], [0.5, 0.5]]
    """
    occ = occupation.clamp_min(0)
    mass = occ.sum(-1, keepdim=True)
    uniform = torch.full_like(occ, 1.0 / occ.shape[-1])
    return torch.where(mass > atol, occ / mass.clamp_min(atol), uniform)


def _thresholds(thresholds: Any, K: int) -> np.ndarray:
    """Validate thresholds into a float ``[K]`` array; ``None`` means all ``+inf``."""
    if thresholds is None:
        return np.full(K, np.inf)
    if isinstance(thresholds, torch.Tensor):
        arr = thresholds.detach().cpu().double().numpy()
    else:
        arr = np.asarray(thresholds, dtype=np.float64)
    arr = np.atleast_1d(arr).astype(np.float64)
    if arr.ndim != 1 or arr.shape[0] != K:
        raise ValueError(
            f"thresholds must have one entry per constraint: expected K={K}, got shape {tuple(arr.shape)}."
        )
    if np.isnan(arr).any() or np.isneginf(arr).any():
        raise ValueError(f"thresholds must be finite (or +inf for 'unconstrained'); got {arr.tolist()}.")
    return arr


_STATUS = {0: "optimal", 2: "infeasible", 3: "unbounded"}


def _least_violation(A_eq, beta: np.ndarray, A_ub, b_ub: np.ndarray) -> float | None:
    """``min_rho max_k (G_k(rho) - alpha_k)`` over the occupation measures (phase one), or None if it fails.

    The policy that comes closest to meeting every threshold: positive when none meets them all.
    """
    n, K = A_eq.shape[1], A_ub.shape[0]
    objective = np.zeros(n + 1)
    objective[-1] = 1.0  # minimise t with G_k - alpha_k <= t
    ub = sparse.hstack([A_ub, sparse.csr_matrix(-np.ones((K, 1)))]).tocsr()
    eq = sparse.hstack([A_eq, sparse.csr_matrix((A_eq.shape[0], 1))]).tocsr()
    try:
        res = linprog(objective, A_ub=ub, b_ub=b_ub, A_eq=eq, b_eq=beta, bounds=[(0, None)] * n + [(None, None)],
                      method="highs")
    except (ValueError, np.linalg.LinAlgError):
        return None
    return float(res.x[-1]) if res.status == 0 and res.x is not None else None


def solve_cmdp_lp(
    model: CMDPModel,
    thresholds: Sequence[float] | torch.Tensor | float | None,
    *,
    maximize: bool | None = None,
    initial: torch.Tensor | int | None = None,
    strict_margin: float = 0.0,
) -> LPResult:
    """Exact constrained optimum from Altman's occupation-measure linear program.

    Variables ``rho(s, a) >= 0``; flow constraints
    ``sum_a rho(s', a) - gamma sum_{s,a} P(s'|s,a) rho(s,a) = beta(s')``; costs
    ``sum rho c_k <= alpha_k - strict_margin``; objective ``sum rho r`` maximised (or
    minimised). Matrices are scipy.sparse and the LP is solved by HiGHS, so a few thousand
    state-action pairs take milliseconds. Infeasibility is reported, never raised.

    Args:
        model: the finite CMDP.
        thresholds: ``[K]`` values ``alpha_k`` (a scalar is accepted when K = 1). ``+inf``
            drops that constraint; ``None`` means unconstrained.
        maximize: objective direction; defaults to ``model.maximize``.
        initial: overrides ``model.initial`` (an ``[S]`` distribution or an int state).
        strict_margin: ``>= 0``; tightens every finite threshold, an approximation of the
            paper's strict feasibility ``G < alpha``.

    Returns:
        :class:`LPResult`. Not feasible: ``status="infeasible"``, ``feasible=False``,
        ``value=nan`` and ``policy``/``constraint``/``occupation`` None.

    Raises:
        ValueError: wrong number of thresholds, NaN/-inf thresholds, negative margin.

    Examples:
        >>> P = torch.eye(2).expand(2, 2, 2).clone()  # action a moves to state a
        >>> R = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
        >>> C = torch.tensor([[0.0, 0.0], [1.0, 1.0]]).unsqueeze(-1)
        >>> m = CMDPModel(P, R, C, torch.tensor([1.0, 0.0]), 0.5)
        >>> res = solve_cmdp_lp(m, [0.5])
        >>> res.status, round(res.value, 6), round(res.constraint.item(), 6)
        ('optimal', 0.5, 0.5)
    """
    S, A, K = model.num_states, model.num_actions, model.num_constraints
    n = S * A
    if maximize is None:
        maximize = model.maximize
    alpha = _thresholds(thresholds, K)
    if not (math.isfinite(strict_margin) and strict_margin >= 0):
        raise ValueError(f"strict_margin must be finite and >= 0, got {strict_margin}.")
    beta = resolve_initial(model, initial).cpu().numpy()
    gamma = model.gamma

    P = model.transition.detach().to("cpu", torch.float64).numpy().reshape(n, S)  # row (s,a), column s'
    r = model.reward.detach().to("cpu", torch.float64).numpy().reshape(n)
    C = model.cost.detach().to("cpu", torch.float64).numpy().reshape(n, K)

    # Flow matrix [S, n]: +1 for rho(s', .) on row s', minus gamma * P(s'|s,a) for every (s,a).
    # Built from the nonzeros of P so sparse models stay sparse (duplicates sum in tocsr()).
    sa, nxt = np.nonzero(P)
    rows = np.concatenate([np.repeat(np.arange(S), A), nxt])
    cols = np.concatenate([np.arange(n), sa])
    vals = np.concatenate([np.ones(n), -gamma * P[sa, nxt]])
    A_eq = sparse.coo_matrix((vals, (rows, cols)), shape=(S, n)).tocsr()

    active = np.isfinite(alpha)
    if active.any():
        A_ub = sparse.csr_matrix(C[:, active].T)
        b_ub = alpha[active] - strict_margin
    else:
        A_ub = b_ub = None
    c = -r if maximize else r

    def fail(status: str, message: str) -> LPResult:
        return LPResult(status=status, feasible=False, value=math.nan, constraint=None, policy=None,
                        occupation=None, message=message, multipliers=None)

    try:
        res = linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=beta, bounds=(0, None), method="highs")
    except (ValueError, np.linalg.LinAlgError) as exc:  # scipy rejects malformed problems with these
        return fail("error", f"linprog failed: {exc}")
    status = _STATUS.get(res.status, "error")
    if status == "error" and active.any():
        # HiGHS can end an infeasible problem with model status Unknown (random MDP, alpha = -3, far below any
        # policy's G): decide feasibility by the phase-one LP, which always has a solution
        least = _least_violation(A_eq, beta, A_ub, b_ub)
        if least is not None and least > 1e-9:
            return fail("infeasible", f"no policy meets the thresholds: the least achievable largest excess of G over "
                                      f"alpha is {least:.6g} (phase-one LP; HiGHS said: {res.message})")
        if least is not None:  # feasible: solve again without presolve, whose reductions failed
            res = linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=beta, bounds=(0, None), method="highs",
                          options={"presolve": False})
            status = _STATUS.get(res.status, "error")
    if status != "optimal" or res.x is None:
        return fail(status, str(res.message))

    x = np.clip(res.x, 0.0, None)  # HiGHS may return -1e-17 for zeros
    occupation = torch.from_numpy(x.reshape(S, A).copy())
    lam = np.zeros(K)
    if active.any() and getattr(res, "ineqlin", None) is not None:
        # marginals = d(min objective)/d b_ub <= 0 in both directions; flip to a positive price.
        lam[active] = -np.asarray(res.ineqlin.marginals)
    return LPResult(
        status="optimal",
        feasible=True,
        value=float(r @ x),
        constraint=torch.from_numpy(C.T @ x),
        policy=policy_from_occupation(occupation),
        occupation=occupation,
        message=str(res.message),
        multipliers=torch.from_numpy(lam).clamp_min(0),
    )
