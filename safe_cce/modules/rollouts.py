"""Evaluating learned policies in an env: batched Monte Carlo returns and state-visit counts."""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor

__all__ = ["table_actor", "rollout_returns", "visit_proportions", "mean_and_standard_error"]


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


@torch.no_grad()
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


def rollout_returns(env, actor, num_steps: int, *, gamma: float | None = None, seed: int = 0,
                    with_path: bool = False) -> TensorDict:
    """Discounted returns of a policy over ``num_steps`` decision steps, per env copy: the one Monte Carlo.

    The batched env's B copies are B independent sample paths from its start distribution;
    the actor samples (``ExplorationType.RANDOM``).

    Args:
        env: a TorchRL env with ``("next", "reward")`` and ``("next", "cost")``.
        actor: a TorchRL actor writing ``"action"``.
        num_steps: decision steps per path.
        gamma: discount (default ``env.gamma``).
        seed: seeds the env's transitions and, in a forked torch RNG, the actor's action
            draws (TorchRL actors sample from the global RNG; the caller's state is restored).
        with_path: also return ``"path"`` ``[H + 1, ...]``: the observations, the start included.

    Returns:
        TensorDict ``[B]`` with ``"value_curve"`` [H] and ``"constraint_curve"`` [H, K]:
        the discounted return accumulated up to each step h, and the final ``"value"`` and
        ``"constraint"`` [K] (and ``"path"`` with ``with_path``). Their mean and standard error
        over the B paths: :func:`mean_and_standard_error`.
    """
    gamma = env.gamma if gamma is None else float(gamma)
    env.set_seed(int(seed))
    with torch.random.fork_rng(), set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(int(seed))
        td = env.rollout(num_steps, actor, break_when_any_done=False)
    if not env.batch_size:
        td = td.unsqueeze(0)
    discount = gamma ** torch.arange(td.shape[-1], dtype=torch.float64)
    reward = td.get(("next", "reward"))[..., 0].double() * discount
    cost = td.get(("next", "cost")).double() * discount[:, None]
    value_curve, constraint_curve = reward.cumsum(-1), cost.cumsum(-2)
    out = TensorDict(
        {"value_curve": value_curve, "constraint_curve": constraint_curve,
         "value": value_curve[..., -1], "constraint": constraint_curve[..., -1, :]},
        batch_size=td.shape[:1],
    )
    if with_path:
        out["path"] = torch.cat([td.get("observation")[:, :1], td.get(("next", "observation"))], dim=1).double()
    return out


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
