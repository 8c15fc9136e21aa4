"""Evaluating learned policies in an env: batched Monte Carlo returns and state-visit counts."""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor

__all__ = ["table_actor", "rollout_returns", "episode_statistics", "visit_proportions", "mean_and_standard_error"]


class _TableLogits(nn.Module):
    def __init__(self, probs: torch.Tensor) -> None:
        super().__init__()
        # log 0 = -inf is what a Categorical needs for a never-taken action
        self.register_buffer("logits", probs.float().log())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.logits[obs.long()]


def table_actor(probs: torch.Tensor, *, in_key="observation", out_key="action") -> ProbabilisticActor:
    """A TorchRL actor that samples from a policy table ``[S, A]`` at integer observations.

    Args:
        probs: ``[S, A]`` row-stochastic table (e.g. an LP or Q-learning policy).

    Examples:
        >>> actor = table_actor(torch.tensor([[0.0, 1.0], [1.0, 0.0]]))
        >>> actor(TensorDict({"observation": torch.tensor([0, 1])}, [2]))["action"]
        tensor([1, 0])
    """
    if probs.dim() != 2:
        raise ValueError(f"probs must be [S, A]; got {tuple(probs.shape)}.")
    module = TensorDictModule(_TableLogits(probs), in_keys=[in_key], out_keys=["logits"])
    return ProbabilisticActor(module, in_keys=["logits"], out_keys=[out_key],
                              distribution_class=torch.distributions.Categorical)


def mean_and_standard_error(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean over dim 0 (the runs) and its standard error ``std / sqrt(n)`` (unbiased std).

    The one standard error of every Monte Carlo estimate (``safe-cce evaluate``, Figs. 8 and 9).
    One run has no spread to measure, so its standard error is NaN (not 0, which would claim an
    exact estimate); :func:`safe_cce.utils.formatting.fmt_se` prints it as ``n/a (one run)``.

    Examples:
        >>> m, se = mean_and_standard_error(torch.tensor([1.0, 3.0]))
        >>> float(m), float(se)
        (2.0, 1.0)
        >>> mean_and_standard_error(torch.tensor([[1.0, 2.0]]))[1]
        tensor([nan, nan])
    """
    n = x.shape[0]
    se = x.std(0, unbiased=True) / math.sqrt(n) if n > 1 else torch.full_like(x[0], math.nan)
    return x.mean(0), se


@torch.no_grad()
def rollout_returns(env, actor, num_steps: int, *, gamma: float | None = None, seed: int = 0,
                    with_path: bool = False) -> TensorDict:
    """Discounted returns of a policy, per episode, over ``num_steps`` decision steps per env copy.

    The batched env's B copies are B independent sample paths from its start distribution;
    the actor samples (``ExplorationType.RANDOM``). A copy whose episode ends (``done``) within
    the ``num_steps`` is reset and starts a new episode, whose return is discounted from its own
    first step: each episode's return is one sample of the policy's value, never a sum across
    resets.

    Args:
        env: a TorchRL env with ``("next", "reward")`` and ``("next", "cost")``.
        actor: a TorchRL actor writing ``"action"``.
        num_steps: decision steps per path.
        gamma: discount (default ``env.gamma``).
        seed: seeds the env's transitions and, in a forked torch RNG, the actor's action
            draws (TorchRL actors sample from the global RNG; the caller's state is restored).
        with_path: also return ``"path"`` ``[H + 1, ...]``: the observations, the start included.

    Returns:
        TensorDict ``[B]`` with

        - ``"value"``, ``"constraint"`` [K]: the return of each path's *first* episode (cut at
          ``num_steps`` if it lasts longer): B independent samples from the start distribution,
          the Monte Carlo estimate ``value.mean()`` (unbiased up to the cut);
        - ``"value_curve"`` [H], ``"constraint_curve"`` [H, K]: the return of the episode in
          progress accumulated up to each step h (it restarts at 0 after a reset);
        - ``"episode_value"`` [H], ``"episode_constraint"`` [H, K]: the return of the path's j-th
          episode at position j (NaN after the last), ``"episode_done"`` [H] whether it ended
          within the rollout, ``"num_episodes"``, and ``"episode_value_mean"`` /
          ``"episode_constraint_mean"`` [K], each path's mean over its ended episodes (its first
          episode's return when none ended). :func:`episode_statistics` pools them over paths;
        - ``"path"`` with ``with_path``.

        Their mean and standard error over the B paths: :func:`mean_and_standard_error`.

    Examples:
        >>> import safe_cce_envs as envs
        >>> env = envs.make("threshold_mdp", batch_size=[2], horizon=3)
        >>> out = rollout_returns(env, table_actor(torch.full((400, 4), 0.25)), 7, seed=0)
        >>> out["num_episodes"].tolist(), out["episode_done"][0, :3].tolist()
        ([3, 3], [True, True, False])
    """
    gamma = env.gamma if gamma is None else float(gamma)
    env.set_seed(int(seed))
    with torch.random.fork_rng(), set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(int(seed))
        td = env.rollout(num_steps, actor, break_when_any_done=False)
    if not env.batch_size:
        td = td.unsqueeze(0)
    td = td.reshape(-1, td.shape[-1])
    B, H = td.shape
    reward = td.get(("next", "reward"))[..., 0].double()
    cost = td.get(("next", "cost")).double()
    cost = cost.reshape(B, H, -1)
    done = td.get(("next", "done")).reshape(B, H)
    # episode index and step within the episode: a new episode opens after every done
    episode = torch.zeros(B, H, dtype=torch.long)
    episode[:, 1:] = done[:, :-1].long().cumsum(-1)
    steps = torch.arange(H).expand(B, H)
    first = torch.zeros(B, H, dtype=torch.long)  # the step each episode opened at
    first[:, 1:] = torch.where(done[:, :-1], steps[:, 1:], torch.zeros_like(steps[:, 1:]))
    first = first.cummax(-1).values
    discount = gamma ** (steps - first).double()
    r, c = reward * discount, cost * discount[..., None]
    if not done[:, :-1].any():  # one episode per path: the plain cumulative sums (bit for bit as before)
        value_curve, constraint_curve = r.cumsum(-1), c.cumsum(-2)
    else:
        curves = _segment_cumsum(torch.cat([r[..., None], c], -1), episode)  # the reward and every cost at once
        value_curve, constraint_curve = curves[..., 0], curves[..., 1:]
    K = c.shape[-1]
    ep_value = torch.zeros(B, H, dtype=torch.float64).scatter_add_(1, episode, r)
    ep_cost = torch.zeros(B, H, K, dtype=torch.float64).scatter_add_(1, episode[..., None].expand(B, H, K), c)
    count = episode[:, -1] + 1
    exists = torch.arange(H)[None] < count[:, None]
    ended = torch.zeros(B, H, dtype=torch.long).scatter_add_(1, episode, done.long()).bool() & exists
    ep_value = torch.where(exists, ep_value, torch.nan)
    ep_cost = torch.where(exists[..., None], ep_cost, torch.nan)
    use = _counted_episodes(ended)
    n_use = use.sum(-1).double()
    value_mean = torch.where(use, ep_value, 0.0).sum(-1) / n_use
    constraint_mean = torch.where(use[..., None], ep_cost, 0.0).sum(-2) / n_use[:, None]
    # the first episode's return: the curve at its last step (the step before the first reset, or H - 1)
    last = torch.where(done.any(-1), done.long().argmax(-1), torch.full((B,), H - 1))
    value = value_curve.gather(1, last[:, None])[:, 0]
    constraint = constraint_curve.gather(1, last[:, None, None].expand(B, 1, K))[:, 0]
    out = TensorDict(
        {"value_curve": value_curve, "constraint_curve": constraint_curve, "value": value, "constraint": constraint,
         "episode_value": ep_value, "episode_constraint": ep_cost, "episode_done": ended, "num_episodes": count,
         "episode_value_mean": value_mean, "episode_constraint_mean": constraint_mean},
        batch_size=[B],
    )
    if with_path:
        out["path"] = torch.cat([td.get("observation")[:, :1], td.get(("next", "observation"))], dim=1).double()
    return out


def _counted_episodes(ended: torch.Tensor) -> torch.Tensor:
    """``[B, H]`` the episodes a path's mean counts: those that ended, or the cut first one when none did."""
    use = ended.clone()
    use[:, 0] |= ~ended.any(-1)
    return use


def _segment_cumsum(x: torch.Tensor, segment: torch.Tensor) -> torch.Tensor:
    """Cumulative sums of ``x`` [B, H, C] along H that restart where ``segment`` [B, H] (nondecreasing) changes."""
    total = x.cumsum(1)
    # the running total just before each segment opened, carried forward over the segment
    before = torch.zeros_like(total)
    before[:, 1:] = total[:, :-1]
    opens = torch.ones_like(segment, dtype=torch.bool)
    opens[:, 1:] = segment[:, 1:] != segment[:, :-1]
    base = torch.where(opens[..., None], before, torch.zeros_like(before))
    idx = torch.where(opens, torch.arange(x.shape[1]).expand_as(segment), torch.zeros_like(segment)).cummax(-1).values
    return total - base.gather(1, idx[..., None].expand_as(total))


def episode_statistics(returns: TensorDict) -> dict[str, torch.Tensor]:
    """Pool :func:`rollout_returns`' per-episode returns over all paths.

    Returns:
        dict with ``"value"`` / ``"constraint"`` [K] (the mean return over every episode that
        ended within the rollout, plus the cut first episode of paths where none ended),
        ``"value_sem"`` / ``"constraint_sem"`` (their standard errors, :func:`mean_and_standard_error`) and ``"episodes"`` (how
        many). Episodes that end early are over-represented among those that fit in a window of
        ``num_steps``; ``returns["value"]`` (the first episodes only) has no such bias.
    """
    use = _counted_episodes(returns.get("episode_done"))
    v = returns.get("episode_value")[use]
    g = returns.get("episode_constraint")[use]
    (value, value_sem), (constraint, constraint_sem) = mean_and_standard_error(v), mean_and_standard_error(g)
    return {"value": value, "constraint": constraint, "value_sem": value_sem, "constraint_sem": constraint_sem,
            "episodes": torch.tensor(v.shape[0])}


@torch.no_grad()
def visit_proportions(env, actor, num_steps: int, *, seed: int = 0) -> torch.Tensor:
    """Fraction of the ``B * num_steps`` visited states that fall in each state of a finite env.

    Returns:
        ``[S]`` proportions summing to 1 (the paper's Fig. 5).
    """
    env.set_seed(int(seed))
    with torch.random.fork_rng(), set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(int(seed))
        td = env.rollout(num_steps, actor, break_when_any_done=False)
    counts = torch.bincount(td.get("observation").reshape(-1), minlength=env.num_states).double()
    return counts / counts.sum()
