"""The Random MDP benchmark (paper section 4.1.1), generated like MDPtoolbox ``example.rand``."""
from __future__ import annotations

from typing import Sequence

import torch

from safe_cce_envs.finite import FiniteCMDPEnv
from safe_cce.cmdp.model import CMDPModel

__all__ = ["RandomMDP", "random_mdp_model"]


def _start(initial_state: int | None, num_states: int) -> torch.Tensor:
    """A point mass on ``initial_state``, or the uniform distribution when it is None."""
    if initial_state is None:
        return torch.full((num_states,), 1.0 / num_states, dtype=torch.float64)
    if isinstance(initial_state, bool) or not isinstance(initial_state, int) or not 0 <= initial_state < num_states:
        raise ValueError(f"initial_state must be an int in [0, {num_states}) or None, got {initial_state!r}.")
    beta = torch.zeros(num_states, dtype=torch.float64)
    beta[initial_state] = 1.0
    return beta


def random_mdp_model(
    num_states: int = 200,
    num_actions: int = 5,
    *,
    gamma: float = 0.9,
    seed: int = 0,
    initial_state: int | None = 0,
    num_constraints: int = 1,
    dtype: torch.dtype = torch.float32,
) -> CMDPModel:
    """Build the Random MDP: a dense random CMDP whose objective is a cost-to-go to minimise.

    Follows MDPtoolbox ``example.rand(S, A)``: for every action ``a`` and state ``s`` a 0/1 mask
    row is drawn as ``u > r`` with ``u ~ U(0,1)^S`` thresholded at its own ``r ~ U(0,1)``
    (a random entry is set to 1 if the row came out empty); then
    ``P(.|s,a) = mask * U(0,1)^S`` normalised and ``R(a,s,s') = mask * U(-1,1)^S``. Each
    constraint cost ``c_k(a,s,s')`` is one more such ``mask * U(-1,1)^S`` draw on the same mask
    (our reading of "a second draw"; the paper's code is not public). The model holds the
    expectations ``R(s,a) = sum_s' P(s'|s,a) R(a,s,s')`` and likewise for costs, so both lie in
    ``[-1, 1]``. Draws are vectorised from a local ``torch.Generator`` in float64 (the same
    numbers as MDPtoolbox's loop in distribution, not bit-for-bit) and cast to ``dtype``.

    Args:
        num_states: ``S`` (paper: 200).
        num_actions: ``A`` (paper: 5).
        gamma: discount factor (paper section 4: 0.9).
        seed: seed of the generator that draws the model.
        initial_state: start state of ``beta`` (paper: state 0); None gives a uniform start.
        num_constraints: number ``K`` of cost draws (paper: 1).
        dtype: floating dtype of the returned tensors.

    Returns:
        A :class:`CMDPModel` with ``maximize=False`` (the objective is a cost-to-go).

    Examples:
        >>> m = random_mdp_model(20, 3, seed=1)
        >>> m.transition.shape, m.cost.shape, m.maximize
        (torch.Size([20, 3, 20]), torch.Size([20, 3, 1]), False)
    """
    S, A, K = int(num_states), int(num_actions), int(num_constraints)
    if S < 1 or A < 1 or K < 1:
        raise ValueError(f"num_states, num_actions, num_constraints must be >= 1, got {S}, {A}, {K}.")
    beta = _start(initial_state, S)
    g = torch.Generator().manual_seed(int(seed))
    u = lambda *shape: torch.rand(*shape, generator=g, dtype=torch.float64)  # noqa: E731
    mask = u(A, S, S) > u(A, S, 1)
    empty = ~mask.any(-1)  # MDPtoolbox guarantees at least one successor per row
    fill = torch.randint(S, (A, S), generator=g)
    mask[empty, fill[empty]] = True
    m = mask.to(torch.float64)
    P = m * u(A, S, S)
    P = P / P.sum(-1, keepdim=True)
    R = m * (2 * u(A, S, S) - 1)
    C = m * (2 * u(K, A, S, S) - 1)  # [K, A, S, S]
    # expectations over s', then to the [S, A(, K)] layout of CMDPModel
    reward = (P * R).sum(-1).T
    cost = (P * C).sum(-1).permute(2, 1, 0)
    return CMDPModel(P.permute(1, 0, 2), reward, cost, beta, gamma, maximize=False).to(dtype=dtype)


class RandomMDP(FiniteCMDPEnv):
    """The Random MDP benchmark as an env (see :func:`random_mdp_model` for the model).

    ``seed`` draws the model and, unless ``env_seed`` is given, also seeds the env's sampling
    generator; pass ``env_seed`` to sample fresh trajectories on the same model.

    Args:
        num_states, num_actions, gamma, seed, initial_state, num_constraints: as in
            :func:`random_mdp_model` (defaults: 200, 5, 0.9, 0, 0, 1).
        alpha: constraint threshold(s). Default -0.5, ours: with the paper's alpha = 0 (figures
            6-7) the constraint of our seed-0 draw does not bind (LP optimum -1.074 either way);
            at -0.5 it does (-0.979 constrained vs -1.074 unconstrained). The paper's 100 of
            figure 8 never binds (|G| <= 1 / (1 - gamma) = 10).
        horizon, batch_size, one_hot, device: as in :class:`FiniteCMDPEnv`.
        env_seed: seed of the sampling generator; defaults to ``seed``.

    Examples:
        >>> env = RandomMDP(num_states=10, num_actions=2, batch_size=(3,))
        >>> env.rollout(4)["next", "cost"].shape
        torch.Size([3, 4, 1])
    """

    def __init__(
        self,
        num_states: int = 200,
        num_actions: int = 5,
        *,
        gamma: float = 0.9,
        seed: int = 0,
        initial_state: int | None = 0,
        num_constraints: int = 1,
        alpha: float | Sequence[float] = -0.5,
        horizon: int = 1000,
        batch_size: Sequence[int] = (),
        one_hot: bool = False,
        device: torch.device | str | None = None,
        env_seed: int | None = None,
    ) -> None:
        model = random_mdp_model(num_states, num_actions, gamma=gamma, seed=seed,
                                 initial_state=initial_state, num_constraints=num_constraints)
        super().__init__(model, thresholds=alpha, horizon=horizon, batch_size=batch_size,
                         one_hot=one_hot, device=device, seed=seed if env_seed is None else env_seed)
        self.config = {
            "name": "random_mdp", "num_states": num_states, "num_actions": num_actions, "gamma": gamma,
            "seed": seed, "initial_state": initial_state, "num_constraints": num_constraints,
            "alpha": self.thresholds.tolist(), "horizon": horizon, "batch_size": list(batch_size),
            "one_hot": one_hot, "env_seed": env_seed,
        }
