"""The Threshold-type MDP benchmark (paper section 4.1.3, Table 2)."""
from __future__ import annotations

from typing import Sequence

import torch

from safe_cce_envs.finite import FiniteCMDPEnv
from safe_cce.cmdp.model import CMDPModel
from safe_cce_envs.random_mdp import _start

__all__ = ["ThresholdMDP", "threshold_model", "BLOCK_REWARDS", "BLOCK_COSTS"]

# Table 2: (reward, constraint) of every state in block b = s // 100
BLOCK_REWARDS = (10.0, 3.0, 0.0, -3.0)
BLOCK_COSTS = (5.0, -1.0, -4.0, -8.0)


def threshold_model(
    num_states: int = 400,
    num_actions: int = 4,
    *,
    gamma: float = 0.9,
    initial_state: int | None = 0,
    block_rewards: Sequence[float] | None = None,
    block_costs: Sequence[float] | None = None,
    dtype: torch.dtype = torch.float32,
) -> CMDPModel:
    """Build the Threshold MDP: ``A`` blocks of ``S / A`` states, action ``a`` jumps to block ``a``.

    Table 2 with block size ``n = S / A`` (paper: 100): the move is deterministic,
    ``s' = n * a + (s mod n)``, and reward and cost depend only on the block ``s // n`` of the
    current state: ``(10, 5), (3, -1), (0, -4), (-3, -8)``. Other sizes keep the rule; for
    ``A != 4`` pass ``block_rewards`` and ``block_costs`` (one per block). With the defaults and
    ``alpha = 0`` the exact LP gives ``V = 100`` (``G = 50``) unconstrained and ``V = 50`` (``G = 0``)
    constrained, mixing blocks 0 and 3; the paper's reported policy (staying in states 100-199
    from state 0) has ``V = 37``, ``G = -4``.

    Args:
        num_states: ``S``, a multiple of ``num_actions`` (paper: 400).
        num_actions: ``A`` = number of blocks (paper: 4).
        gamma: discount factor (paper: 0.9).
        initial_state: start index (paper: 0); None gives a uniform start.
        block_rewards, block_costs: per-block values; default to Table 2 (needs ``A = 4``).
        dtype: floating dtype of the returned tensors.

    Returns:
        A :class:`CMDPModel` with ``K = 1`` and ``maximize=True``.

    Examples:
        >>> m = threshold_model()
        >>> int(m.transition[150, 3].argmax()), m.reward[150, 0].item(), m.cost[150, 0, 0].item()
        (350, 3.0, -1.0)
    """
    S, A = int(num_states), int(num_actions)
    if A < 1 or S < A or S % A:
        raise ValueError(f"num_states ({S}) must be a positive multiple of num_actions ({A}).")
    rewards = BLOCK_REWARDS if block_rewards is None else tuple(block_rewards)
    costs = BLOCK_COSTS if block_costs is None else tuple(block_costs)
    if len(rewards) != A or len(costs) != A:
        raise ValueError(
            f"need one reward and one cost per block: expected {A} values each, got "
            f"{len(rewards)} rewards and {len(costs)} costs (Table 2 defines them for num_actions=4 only)."
        )
    n = S // A
    beta = _start(initial_state, S)
    s = torch.arange(S)
    nxt = n * torch.arange(A).unsqueeze(0) + (s % n).unsqueeze(1)  # [S, A]
    P = torch.nn.functional.one_hot(nxt, S).to(torch.float64)
    block = s // n
    reward = torch.tensor(rewards, dtype=torch.float64)[block].unsqueeze(1).expand(S, A).clone()
    cost = torch.tensor(costs, dtype=torch.float64)[block].reshape(S, 1, 1).expand(S, A, 1).clone()
    return CMDPModel(P, reward, cost, beta, gamma).to(dtype=dtype)


class ThresholdMDP(FiniteCMDPEnv):
    """The Threshold MDP benchmark as an env (see :func:`threshold_model`).

    The model is deterministic; ``seed`` only seeds the env's sampling generator (which matters
    only for a random start, ``initial_state=None``).

    Args:
        num_states, num_actions, gamma, initial_state, block_rewards, block_costs: as in
            :func:`threshold_model` (defaults 400, 4, 0.9, 0, Table 2).
        alpha: constraint threshold (paper: 0).
        horizon, batch_size, one_hot, device: as in :class:`FiniteCMDPEnv`.
        seed: seed of the sampling generator.

    Examples:
        >>> env = ThresholdMDP(batch_size=(2,), seed=0)
        >>> env.rollout(3)["next", "observation"].shape
        torch.Size([2, 3])
    """

    def __init__(
        self,
        num_states: int = 400,
        num_actions: int = 4,
        *,
        gamma: float = 0.9,
        initial_state: int | None = 0,
        block_rewards: Sequence[float] | None = None,
        block_costs: Sequence[float] | None = None,
        alpha: float | Sequence[float] = 0.0,
        horizon: int = 1000,
        batch_size: Sequence[int] = (),
        one_hot: bool = False,
        device: torch.device | str | None = None,
        seed: int | None = 0,
    ) -> None:
        model = threshold_model(num_states, num_actions, gamma=gamma, initial_state=initial_state,
                                block_rewards=block_rewards, block_costs=block_costs)
        super().__init__(model, thresholds=alpha, horizon=horizon, batch_size=batch_size,
                         one_hot=one_hot, device=device, seed=seed)
        self.config = {
            "name": "threshold_mdp", "num_states": num_states, "num_actions": num_actions, "gamma": gamma,
            "initial_state": initial_state,
            "block_rewards": None if block_rewards is None else [float(x) for x in block_rewards],
            "block_costs": None if block_costs is None else [float(x) for x in block_costs],
            "alpha": self.thresholds.tolist(), "horizon": horizon, "batch_size": list(batch_size),
            "one_hot": one_hot, "seed": seed,
        }
