"""A batched TorchRL environment that samples a finite constrained MDP given as tensors."""
from __future__ import annotations

from typing import Any, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

from safe_cce.cmdp.model import CMDPModel
from safe_cce.utils.seeding import make_generator

__all__ = ["FiniteCMDPEnv"]


class FiniteCMDPEnv(EnvBase):
    """Simulates a :class:`~safe_cce.cmdp.model.CMDPModel` as a TorchRL environment, with costs.

    The env is stateless, like torchrl's ``PendulumEnv``: the current state index and step
    counter travel in the tensordict, ``_step`` reads them and returns the next ones, and the
    only mutable member is a private ``torch.Generator``. All ``B`` copies move with one
    ``torch.multinomial`` call on the gathered rows ``P[s, a]`` (``[B, S]``).

    Each step emits the *expected* one-step signals of the model, ``reward = R[s, a]`` and
    ``cost = C[s, a, :]`` (the same means as transition-level rewards, with less noise), so
    Monte Carlo returns estimate exactly the ``V^beta`` / ``G^beta`` that exact solvers compute
    from ``env.model``. The CMDP is infinite-horizon: ``terminated`` is always False and
    ``truncated`` rises when ``time_step`` reaches ``horizon``.

    Data contract (``*B`` = ``batch_size``):

    - ``"observation"``: int64 ``[*B]`` state index, ``Categorical(n=S)``.
    - ``"observation_one_hot"``: float32 ``[*B, S]`` (only when ``one_hot=True``).
    - ``"time_step"``: int64 ``[*B, 1]``, steps since the last reset (not ``"step_count"``,
      which belongs to torchrl's ``StepCounter`` transform).
    - ``"action"``: int64 ``[*B]`` action index, ``Categorical(n=A)``.
    - ``("next", "reward")``: float32 ``[*B, 1]``; ``("next", "cost")``: float32 ``[*B, K]``;
      both live in the reward spec, so rollouts, collectors and
      ``RewardSum(in_keys=["reward", "cost"])`` carry them. ``env.reward_key`` is ambiguous
      and raises: pass keys explicitly.
    - ``"done"``, ``"terminated"``, ``"truncated"``: bool ``[*B, 1]``.
    - ``"_state"`` (int64 ``[*B]``) and ``"_time_step"`` (int64 ``[*B, 1]``): the env's own copy of
      the state and clock, which ``_step`` reads, so transforms may drop or cast ``observation``
      and ``time_step`` (``ExcludeTransform``, ``DTypeCastTransform``); an input without them
      (a hand-made TensorDict) falls back on ``observation`` / ``time_step``.

    Args:
        model: the finite CMDP (transition ``[S, A, S]``, reward ``[S, A]``, cost
            ``[S, A, K]``, initial ``[S]``, gamma). It is moved to ``device`` and kept with its
            floating dtype.

    Keyword Args:
        thresholds: constraint levels ``alpha`` ``[K]`` (a scalar is broadcast). Defaults to
            zeros (the paper's ``alpha = 0``); subclasses pass their benchmark default.
        horizon: steps before ``truncated`` is set. Defaults to 1000.
        batch_size: number of independent copies, ``()`` or ``(B,)`` (any shape works).
        one_hot: also emit ``"observation_one_hot"``. Defaults to False.
        device: where tensors and the generator live. Defaults to the CPU.
        seed: seed of the private sampling generator; None draws fresh OS entropy (the
            global torch RNG is never read or advanced).

    Attributes:
        model, thresholds, gamma, num_states, num_actions, num_constraints, horizon, and
        config (a JSON-serialisable dict of the arguments that rebuild the env).

    Examples:
        >>> import torch
        >>> from safe_cce_envs import CMDPModel, FiniteCMDPEnv
        >>> P = torch.tensor([[[0.5, 0.5], [1.0, 0.0]], [[0.0, 1.0], [1.0, 0.0]]])
        >>> model = CMDPModel(P, torch.ones(2, 2), torch.zeros(2, 2, 1), torch.tensor([1.0, 0.0]), 0.9)
        >>> env = FiniteCMDPEnv(model, horizon=10, batch_size=(4,), seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "cost"].shape
        torch.Size([4, 3, 1])
    """

    _supports_set_state = True

    def __init__(
        self,
        model: CMDPModel,
        *,
        thresholds: torch.Tensor | Sequence[float] | float | None = None,
        horizon: int = 1000,
        batch_size: Sequence[int] | torch.Size = (),
        one_hot: bool = False,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ) -> None:
        if not isinstance(model, CMDPModel):
            raise TypeError(f"model must be a CMDPModel, got {type(model).__name__}.")
        if not model.transition.is_floating_point():
            raise TypeError(f"model tensors must be floating point, got {model.transition.dtype}.")
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be a positive int, got {horizon!r}.")
        batch_size = torch.Size(batch_size)
        super().__init__(device=device, batch_size=batch_size)
        self.model = model.to(self.device)
        self.horizon = horizon
        self.one_hot = bool(one_hot)
        self.thresholds = self._check_thresholds(thresholds)
        self.config: dict[str, Any] = {"name": "finite", "horizon": horizon, "one_hot": self.one_hot,
                                       "batch_size": list(batch_size)}
        self._make_specs()
        self.set_seed(torch.Generator().seed() if seed is None else seed)

    # -- convenience views of the model -------------------------------------------------
    @property
    def gamma(self) -> float:
        return self.model.gamma

    @property
    def num_states(self) -> int:
        return self.model.num_states

    @property
    def num_actions(self) -> int:
        return self.model.num_actions

    @property
    def num_constraints(self) -> int:
        return self.model.num_constraints

    def _check_thresholds(self, thresholds) -> torch.Tensor:
        K = self.model.num_constraints
        if thresholds is None:
            return torch.zeros(K, device=self.device)
        t = torch.as_tensor(thresholds, dtype=torch.float32).to(self.device)
        if t.dim() == 0:
            t = t.expand(K).clone()
        if t.dim() != 1 or t.numel() != K:
            raise ValueError(
                f"thresholds has shape {tuple(t.shape)} but the model has {K} constraint(s); "
                f"expected K={K} values (or one scalar)."
            )
        if not torch.isfinite(t).all():
            raise ValueError("thresholds must be finite.")
        return t

    def _make_specs(self) -> None:
        B, S, A, K = self.batch_size, self.num_states, self.num_actions, self.num_constraints
        obs = {
            "observation": Categorical(n=S, shape=B, dtype=torch.int64, device=self.device),
            "time_step": Bounded(low=0, high=self.horizon, shape=(*B, 1), dtype=torch.int64,
                                 device=self.device),
        }
        if self.one_hot:
            obs["observation_one_hot"] = OneHot(n=S, shape=(*B, S), dtype=torch.float32, device=self.device)
        # _step reads the state from its input, so it is env input too; under private keys that
        # transforms of observation / time_step do not touch
        obs["_state"] = obs["observation"].clone()
        obs["_time_step"] = obs["time_step"].clone()
        self.observation_spec = Composite(obs, shape=B, device=self.device)
        self.state_spec = Composite(
            _state=obs["observation"].clone(), _time_step=obs["time_step"].clone(), shape=B, device=self.device,
        )
        self.action_spec = Categorical(n=A, shape=B, dtype=torch.int64, device=self.device)
        self.reward_spec = Composite(
            reward=Unbounded(shape=(*B, 1), dtype=torch.float32, device=self.device),
            cost=Unbounded(shape=(*B, K), dtype=torch.float32, device=self.device),
            shape=B, device=self.device,
        )
        flag = lambda: Categorical(n=2, shape=(*B, 1), dtype=torch.bool, device=self.device)  # noqa: E731
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=B,
                                   device=self.device)

    # -- dynamics -----------------------------------------------------------------------
    def _observe(self, state: torch.Tensor, time_step: torch.Tensor) -> dict[str, torch.Tensor]:
        out = {"observation": state, "time_step": time_step, "_state": state, "_time_step": time_step}
        if self.one_hot:
            out["observation_one_hot"] = torch.nn.functional.one_hot(state, self.num_states).to(torch.float32)
        return out

    def _flags(self, truncated: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"done": truncated.clone(), "terminated": torch.zeros_like(truncated), "truncated": truncated}

    def _check_index(self, x: torch.Tensor, n: int, what: str) -> torch.Tensor:
        if x.dtype.is_floating_point or x.dtype == torch.bool:
            raise ValueError(f"{what} must be an integer index in [0, {n}), got dtype {x.dtype}.")
        if x.numel() != self.batch_size.numel():
            raise ValueError(f"{what} has shape {tuple(x.shape)}; expected {tuple(self.batch_size)} indices.")
        x = x.reshape(self.batch_size).long()
        if ((x < 0) | (x >= n)).any():
            bad = x[(x < 0) | (x >= n)].flatten()[0].item()
            raise ValueError(f"{what} {bad} out of range: valid {what}s are 0..{n - 1} (range [0, {n})).")
        return x

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        m = self.model
        s = tensordict.get("_state", None)
        if s is None:
            s = self._check_index(tensordict["observation"], self.num_states, "observation")
        a = self._check_index(tensordict["action"], self.num_actions, "action")
        rows = m.transition[s, a].reshape(-1, self.num_states)  # [B, S]
        nxt = torch.multinomial(rows, 1, generator=self.rng).reshape(self.batch_size)
        t = tensordict.get("_time_step", None)
        t = (tensordict["time_step"] if t is None else t) + 1
        out = {
            **self._observe(nxt, t),
            "reward": m.reward[s, a].unsqueeze(-1).to(torch.float32),
            "cost": m.cost[s, a].to(torch.float32),
            **self._flags(t >= self.horizon),
        }
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B = self.batch_size
        time_step = torch.zeros((*B, 1), dtype=torch.int64, device=self.device)
        if kwargs.get("set_state") and tensordict is not None and "observation" in tensordict.keys():
            # deterministic reset to a given state (e.g. to evaluate from every start state)
            state = self._check_index(tensordict["observation"], self.num_states, "observation")
        else:
            n = max(B.numel(), 1)
            state = torch.multinomial(self.model.initial, n, replacement=True, generator=self.rng).reshape(B)
            reset = None if tensordict is None else tensordict.get("_reset", None)
            keys = () if tensordict is None else tensordict.keys()
            own = "_state" in keys
            if reset is not None and (own or "observation" in keys):
                # partial reset: copies outside the mask keep their state and clock
                keep = ~reset.reshape(B)
                state = torch.where(keep, tensordict["_state" if own else "observation"], state)
                time_step = torch.where(keep.unsqueeze(-1), tensordict["_time_step" if own else "time_step"],
                                        time_step)
        out = {**self._observe(state, time_step), **self._flags(torch.zeros((*B, 1), dtype=torch.bool,
                                                                            device=self.device))}
        return TensorDict(out, batch_size=B, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self.rng = make_generator(seed, self.device)
