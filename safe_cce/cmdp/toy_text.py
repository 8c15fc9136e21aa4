"""A gymnasium toy-text env's own transition table (``env.unwrapped.P``) as a :class:`CMDPModel`.

FrozenLake, CliffWalking and Taxi publish their exact model as ``P[s][a] = [(prob, s', reward,
done), ...]``; with a cost on the state a step enters, it is a finite CMDP whose LP optimum and exact
policy values are the truth a run on the env (through torchrl's ``GymEnv``) is judged against.
"""
from __future__ import annotations

from typing import Callable

import torch

from safe_cce.cmdp.model import CMDPModel

__all__ = ["toy_text_model"]


def toy_text_model(table: dict, cost: Callable[[int], float], initial: torch.Tensor, gamma: float) -> CMDPModel:
    """The CMDP of a toy-text table: a step that ends its episode leads to one absorbing state (index
    ``S``, worth 0), and the cost of a step is ``cost(s')`` of the state it enters.

    Args:
        table: ``env.unwrapped.P`` of ``S`` states.
        cost: ``s' -> cost`` of entering state ``s'``.
        initial: ``[S]`` the start distribution (e.g. Taxi's ``initial_state_distrib``).
        gamma: the discount.

    Returns:
        the model over ``S + 1`` states (the absorbing one last, starting with probability 0).

    Examples:
        >>> table = {0: {0: [(1.0, 1, 0.0, False)]}, 1: {0: [(0.5, 0, 1.0, False), (0.5, 1, 1.0, True)]}}
        >>> m = toy_text_model(table, lambda s: float(s == 1), torch.tensor([1.0, 0.0]), 0.9)
        >>> m.transition[1, 0].tolist(), m.reward[:2, 0].tolist(), m.cost[:2, 0, 0].tolist()
        ([0.5, 0.0, 0.5], [0.0, 1.0], [1.0, 0.5])
    """
    S, A = len(table), len(table[0])
    P = torch.zeros(S + 1, A, S + 1, dtype=torch.float64)
    R = torch.zeros(S + 1, A, dtype=torch.float64)
    C = torch.zeros(S + 1, A, 1, dtype=torch.float64)
    for s in range(S):
        for a in range(A):
            for prob, s2, r, done in table[s][a]:
                P[s, a, S if done else s2] += prob
                R[s, a] += prob * r
                C[s, a, 0] += prob * float(cost(s2))
    P[S, :, S] = 1.0
    start = torch.zeros(S + 1, dtype=torch.float64)
    start[:S] = torch.as_tensor(initial, dtype=torch.float64).reshape(-1)
    return CMDPModel(P, R, C, start, gamma)
