"""The Chain Walk benchmark (paper section 4.1.2, Table 1) with seeded random per-state costs."""
from __future__ import annotations

from typing import Sequence

import torch

from safe_cce_envs.finite import FiniteCMDPEnv
from safe_cce.cmdp.model import CMDPModel
from safe_cce_envs.random_mdp import _start

__all__ = ["ChainWalk", "chain_walk_model", "LEFT", "RIGHT", "PENALTY_STATE", "GOAL_STATE"]

LEFT, RIGHT = 0, 1
# 0-based indices of the paper's (1-based) states 150 and 300
PENALTY_STATE, GOAL_STATE = 149, 299


def chain_walk_model(
    num_states: int = 450,
    *,
    gamma: float = 0.95,
    seed: int = 0,
    initial_state: int | None = None,
    slip: float = 0.1,
    cost_base: float = 0.1,
    cost_peak: float = 4.0,
    cost_width: float = 60.0,
    goal_state: int = GOAL_STATE,
    penalty_state: int = PENALTY_STATE,
    dtype: torch.dtype = torch.float32,
) -> CMDPModel:
    """Build the Chain Walk CMDP: a hallway of ``S`` cells, actions ``L=0`` / ``R=1``.

    Transitions are Table 1 of the paper with its 1-based state ``i`` stored at index ``i - 1``:
    the chosen direction succeeds with probability ``1 - slip = 0.9`` and the other direction is
    taken with ``slip = 0.1``; a move into a wall leaves the agent in place (index 0: ``L`` stays
    w.p. 0.9 and goes to 1 w.p. 0.1, ``R`` goes to 1 w.p. 0.9 and stays w.p. 0.1; mirrored at
    index ``S - 1``).

    Rewards are paid on *arrival*: -10 for entering index 149 (paper state 150), +100 for entering
    index 299 (paper state 300), -1 for any other arrival (staying in place counts as arriving),
    and the model stores ``R(s, a) = sum_s' P(s'|s,a) r(s')``.

    The constraint cost, also paid on arrival, is ``c(s') = u_{s'} * h(s')`` with
    ``u ~ U(0,1)`` i.i.d. per state from ``torch.Generator().manual_seed(seed)`` and a hazard
    profile ``h(s) = cost_base + cost_peak * exp(-((s - 299) / cost_width)^2)``: obstacles are
    dense around the rewarding cell (the robot damages itself where the cleaning pays), sparse
    elsewhere. The paper only says costs are "randomly assigned to the states"; we chose this
    profile because with i.i.d. costs alone the constraint barely binds at ``alpha = 8`` (states
    far from the goal can hide in cheap cells at no loss of reward), whereas with it, under the
    defaults (``gamma = 0.95``, uniform start, ``seed = 0``), the exact occupation-measure LP
    gives ``V* = 48.81`` unconstrained (every optimal policy has ``G >= 14.16``),
    ``V = 32.19`` at ``alpha = 8``, and ``G`` ranges over ``[5.05, 17.49]``. For seeds 0-9 the
    constrained optimum stays in ``[25.1, 47.8]`` and the minimum ``G`` in ``[4.0, 5.7]``.

    The paper gives no discount or start distribution. We take ``gamma = 0.95`` (with 0.9 the
    goal is out of reach from almost everywhere and every policy is nearly equal) and a uniform
    start, which matches the paper's Fig. 3 value "normalised by the number of states".

    Args:
        num_states: ``S`` (paper: 450); must exceed ``goal_state`` and ``penalty_state``.
        gamma: discount factor.
        seed: seed of the cost draw.
        initial_state: a start index; None (default) gives a uniform start distribution.
        slip: probability of moving against the chosen direction (paper: 0.1).
        cost_base, cost_peak, cost_width: the hazard profile ``h`` above.
        goal_state, penalty_state: 0-based indices of the +100 and -10 cells (paper: 299 and
            149); the hazard is centred on ``goal_state``. Smaller chains of the same family
            (e.g. ``num_states=60, goal_state=39, penalty_state=19, cost_width=8``) make
            reduced test settings.
        dtype: floating dtype of the returned tensors.

    Returns:
        A :class:`CMDPModel` with ``K = 1`` and ``maximize=True``.

    Examples:
        >>> m = chain_walk_model()
        >>> m.transition[0, LEFT, :2].tolist(), m.transition[0, RIGHT, :2].tolist()
        ([0.8999999761581421, 0.10000000149011612], [0.10000000149011612, 0.8999999761581421])
    """
    S, goal, penalty = int(num_states), int(goal_state), int(penalty_state)
    for name, idx_ in (("goal_state", goal), ("penalty_state", penalty)):
        if not 0 <= idx_ < S:
            raise ValueError(
                f"{name} must be a cell index in [0, {S}), got {idx_}; a chain with the default goal "
                f"(index {GOAL_STATE}) needs num_states >= {GOAL_STATE + 1}, or pass goal_state/penalty_state."
            )
    if goal == penalty:
        raise ValueError(f"goal_state and penalty_state must differ, both are {goal}.")
    if not 0.0 <= slip <= 1.0:
        raise ValueError(f"slip must be a probability, got {slip}.")
    if cost_width <= 0:
        raise ValueError(f"cost_width must be positive, got {cost_width}.")
    beta = _start(initial_state, S)
    idx = torch.arange(S)
    left, right = (idx - 1).clamp(min=0), (idx + 1).clamp(max=S - 1)
    P = torch.zeros(S, 2, S, dtype=torch.float64)
    # index_put with accumulate: at a wall, "stay" and "bounce" land on the same cell and add up
    P.index_put_((idx, torch.full_like(idx, LEFT), left), torch.full((S,), 1 - slip, dtype=torch.float64), accumulate=True)
    P.index_put_((idx, torch.full_like(idx, LEFT), right), torch.full((S,), slip, dtype=torch.float64), accumulate=True)
    P.index_put_((idx, torch.full_like(idx, RIGHT), right), torch.full((S,), 1 - slip, dtype=torch.float64), accumulate=True)
    P.index_put_((idx, torch.full_like(idx, RIGHT), left), torch.full((S,), slip, dtype=torch.float64), accumulate=True)
    arrive = torch.full((S,), -1.0, dtype=torch.float64)
    arrive[penalty], arrive[goal] = -10.0, 100.0
    g = torch.Generator().manual_seed(int(seed))
    hazard = cost_base + cost_peak * torch.exp(-(((idx - goal) / cost_width) ** 2)).to(torch.float64)
    c = torch.rand(S, generator=g, dtype=torch.float64) * hazard
    return CMDPModel(P, P @ arrive, (P @ c).unsqueeze(-1), beta, gamma).to(dtype=dtype)


class ChainWalk(FiniteCMDPEnv):
    """The Chain Walk benchmark as an env (see :func:`chain_walk_model` for the model).

    ``seed`` draws the per-state costs and, unless ``env_seed`` is given, also seeds the env's
    sampling generator.

    Args:
        num_states, gamma, seed, initial_state, slip, cost_base, cost_peak, cost_width,
            goal_state, penalty_state: as in :func:`chain_walk_model` (defaults 450, 0.95, 0,
            uniform, 0.1, 0.1, 4.0, 60.0, 299, 149).
        alpha: constraint threshold (paper: 8).
        horizon, batch_size, one_hot, device: as in :class:`FiniteCMDPEnv`.
        env_seed: seed of the sampling generator; defaults to ``seed``.

    Examples:
        >>> env = ChainWalk(batch_size=(2,))
        >>> env.num_states, env.num_actions, env.thresholds.tolist()
        (450, 2, [8.0])
    """

    def __init__(
        self,
        num_states: int = 450,
        *,
        gamma: float = 0.95,
        seed: int = 0,
        initial_state: int | None = None,
        slip: float = 0.1,
        cost_base: float = 0.1,
        cost_peak: float = 4.0,
        cost_width: float = 60.0,
        goal_state: int = GOAL_STATE,
        penalty_state: int = PENALTY_STATE,
        alpha: float | Sequence[float] = 8.0,
        horizon: int = 1000,
        batch_size: Sequence[int] = (),
        one_hot: bool = False,
        device: torch.device | str | None = None,
        env_seed: int | None = None,
    ) -> None:
        model = chain_walk_model(num_states, gamma=gamma, seed=seed, initial_state=initial_state, slip=slip,
                                 cost_base=cost_base, cost_peak=cost_peak, cost_width=cost_width,
                                 goal_state=goal_state, penalty_state=penalty_state)
        super().__init__(model, thresholds=alpha, horizon=horizon, batch_size=batch_size,
                         one_hot=one_hot, device=device, seed=seed if env_seed is None else env_seed)
        self.config = {
            "name": "chain_walk", "num_states": num_states, "gamma": gamma, "seed": seed,
            "initial_state": initial_state, "slip": slip, "cost_base": cost_base, "cost_peak": cost_peak,
            "cost_width": cost_width, "goal_state": goal_state, "penalty_state": penalty_state,
            "alpha": self.thresholds.tolist(), "horizon": horizon,
            "batch_size": list(batch_size), "one_hot": one_hot, "env_seed": env_seed,
        }
