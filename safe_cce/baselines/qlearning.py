"""Tabular Q-learning (unconstrained), batched over the copies of a finite env.

The paper's Fig. 5 baseline: it maximises the discounted return and ignores the cost, with
as many environment samples as the constrained-CEM run consumed.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict
from tqdm.auto import trange

__all__ = ["q_learning"]


def q_learning(
    env,
    num_steps: int,
    *,
    epsilon: float = 0.1,
    step_power: float = 0.7,
    maximize: bool | None = None,
    seed: int = 0,
    progress: bool = False,
) -> TensorDict:
    """Run one independent epsilon-greedy Q-learner per env copy for ``num_steps`` steps each.

    Each learner keeps its own table ``Q [S, A]``; the update at visit n of (s, a) uses the
    step size ``n ** -step_power`` (a Robbins-Monro schedule for ``step_power`` in (0.5, 1]).
    All copies step together through the batched env; there is no loop over copies.

    Args:
        env: a :class:`~safe_cce_envs.FiniteCMDPEnv` (batched ``[B]`` or unbatched).
        num_steps: steps per copy.
        epsilon: exploration probability.
        step_power: exponent of the per-pair step size.
        maximize: objective direction (default: the env model's).
        seed: seeds the env and the exploration draws.
        progress: show a tqdm bar.

    Returns:
        TensorDict ``[B]`` (``[]`` unbatched) with ``"q"`` [S, A], the greedy ``"policy"``
        [S, A] (one-hot rows) and ``"visits"`` [S, A].

    Examples:
        >>> import safe_cce_envs as envs
        >>> out = q_learning(envs.ThresholdMDP(batch_size=[8]), 300, seed=0)
        >>> out["policy"].shape, out["visits"].sum((-2, -1)).unique().tolist()  # 300 visits per copy
        (torch.Size([8, 400, 4]), [300.0])
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}.")
    if not 0 <= epsilon <= 1:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon}.")
    maximize = env.model.maximize if maximize is None else maximize
    sign = 1.0 if maximize else -1.0
    batch = env.batch_size
    B = int(torch.Size(batch).numel())
    S, A, gamma = env.num_states, env.num_actions, env.gamma
    gen = torch.Generator().manual_seed(int(seed))
    env.set_seed(int(seed))
    q = torch.zeros(B, S, A, dtype=torch.float64)
    visits = torch.zeros(B, S, A, dtype=torch.float64)
    rows = torch.arange(B)
    td = env.reset()
    for _ in trange(num_steps, disable=not progress, desc="q-learning", leave=False):
        s = td.get("observation").reshape(B)
        greedy = (sign * q[rows, s]).argmax(-1)
        explore = torch.rand(B, generator=gen) < epsilon
        random_a = torch.randint(A, (B,), generator=gen)
        a = torch.where(explore, random_a, greedy)
        td.set("action", a.reshape(batch))
        td, nxt = env.step_and_maybe_reset(td)
        r = td.get(("next", "reward")).reshape(B).double()
        s2 = td.get(("next", "observation")).reshape(B)
        alive = (~td.get(("next", "terminated")).reshape(B)).double()
        # store Q in the user's sign; the max over next actions follows the objective direction
        target = r + gamma * alive * sign * (sign * q[rows, s2]).amax(-1)
        visits[rows, s, a] += 1
        q[rows, s, a] += visits[rows, s, a].pow(-step_power) * (target - q[rows, s, a])
        td = nxt
    policy = torch.nn.functional.one_hot((sign * q).argmax(-1), A).double()
    out = TensorDict({"q": q, "policy": policy, "visits": visits}, batch_size=[B])
    return out.reshape(batch) if len(batch) else out[0]
