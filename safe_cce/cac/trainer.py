"""The constrained actor-critic trainer (the deviations from Bhatnagar 2010: :mod:`safe_cce.cac`)."""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Callable, Sequence, Union

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs import EnvBase

from safe_cce.cac.spsa import rademacher
from safe_cce.cac.timescales import check_timescales
from safe_cce.modules.features import StateFeatures
from safe_cce.modules.policies import PolicyPopulation
from safe_cce.utils.attributes import optional_attribute
from safe_cce.utils.schedules import PowerSchedule, ScheduleLike, as_step_size
from safe_cce.utils.seeding import make_generator
from safe_cce.trainers.contract import run_trainer

__all__ = ["ConstrainedActorCritic"]

NestedKey = Union[str, tuple]


class ConstrainedActorCritic(nn.Module):
    """Constrained actor-critic: TD(0) critics, SPSA actor, Lagrange-multiplier ascent.

    Maximises the Lagrangian ``L = V - sum_k lambda_k (G_k - alpha_k)`` over the policy
    parameters and minimises it over ``lambda >= 0`` on three timescales, with ``R`` replicas
    in one batched env of batch ``[2R]`` (nominal then perturbed copies). The updates, and the
    deviations from Bhatnagar (2010), are in the package docstring (:mod:`safe_cce.cac`).

    Args:
        env: a TorchRL env with batch size ``[2R]`` and discrete actions (e.g.
            :class:`~safe_cce_envs.finite.FiniteCMDPEnv`), emitting ``reward_key`` ``[2R, 1]`` and
            ``cost_key`` ``[2R, K]``.
        policy: a :class:`~safe_cce.modules.policies.PolicyPopulation`; ``theta`` is its parameter.
        features: the critics' linear features ``phi`` (any
            :class:`~safe_cce.modules.features.StateFeatures`).

    Keyword Args:
        thresholds: ``[K]`` constraint levels ``alpha``; defaults to ``env.thresholds``.
        maximize: objective direction; defaults to ``env.model.maximize`` (True without a model).
        gamma: discount; defaults to ``env.gamma``.
        initial_features: ``E_beta[phi]`` ``[m]``; defaults to ``phi`` averaged under
            ``env.model.initial`` (required for envs without a finite model).
        critic_step, actor_step, multiplier_step: ``a(n)``, ``b(n)``, ``c(n)`` as callables of
            the critic step ``n`` (or constants). Defaults: ``PowerSchedule(0.2 / q, 0.55, 1e4)``
            with ``q = max(1, mean ||phi(s)||^2)`` (over the model's states, or the first reset's
            observations without a model): a TD(0) step stays stable while ``a ||phi||^2 < 2``, so
            features with a large norm get a smaller step (one-hot features: ``q = 1``, the
            tuned ``0.2``; a given ``critic_step`` is used as is),
            ``PowerSchedule(15, 0.7, 1e4)``, ``PowerSchedule(0.02, 0.9, 1e4)`` (tuned on
            10-state CMDPs with one-step signals in ``[-1, 1]`` and gamma 0.8: values of order
            1-5, SPSA differences ``L~ - L`` of order 0.1; scale ``b`` inversely with the value
            scale of another problem).
        perturbation: SPSA size ``delta``. Defaults to 1.5 (in logit units for a tabular
            softmax: large enough for ``L~ - L`` to stand out of the critics' noise).
        actor_every: env steps between actor/multiplier moves, so that the critics partly
            track each new perturbation before it is used. Defaults to 100.
        steps_per_iteration: env steps per :meth:`step`. Defaults to 1.
        theta_max: half-width of the box that ``theta`` is projected on. Defaults to 3 (logit
            gaps up to 6, i.e. ~0.25 % off-policy mass with two actions; a wider box lets the
            softmax saturate, where its gradient vanishes and the actor cannot follow a rising
            multiplier back).
        lambda_max: multiplier cap. Defaults to 100.
        initial_theta: ``[d]`` or ``[R, d]``; defaults to zeros (uniform softmax).
        initial_multiplier: ``[K]`` or ``[R, K]``; defaults to zeros.
        sync_perturbed_critic: copy ``u`` into ``u~`` whenever ``Delta`` is redrawn.
        validate_timescales: raise if :func:`~safe_cce.cac.check_timescales` fails on the three schedules.
        seed: an int or a ``torch.Generator`` for actions and perturbations (checkpointed).
        dtype: floating dtype of parameters and critics.
        observation_key, action_key, reward_key, cost_key, terminated_key: env keys.

    Examples:
        >>> from safe_cce_envs import FiniteCMDPEnv
        >>> from safe_cce_envs.random_mdp import random_mdp_model
        >>> from safe_cce.modules.features import OneHotFeatures
        >>> from safe_cce.modules.policies import SoftmaxPopulation
        >>> model = random_mdp_model(6, 2, seed=0)
        >>> env = FiniteCMDPEnv(model, thresholds=0.0, batch_size=(4,), seed=0)  # R = 2
        >>> cac = ConstrainedActorCritic(env, SoftmaxPopulation(OneHotFeatures(6), 2), OneHotFeatures(6))
        >>> log = cac.run(20)
        >>> log["multiplier"].shape, int(log["env_steps"][-1]), cac.policy_table(6).shape
        (torch.Size([20, 1]), 80, torch.Size([2, 6, 2]))
    """

    def __init__(
        self,
        env: EnvBase,
        policy: PolicyPopulation,
        features: StateFeatures,
        *,
        thresholds: torch.Tensor | Sequence[float] | float | None = None,
        maximize: bool | None = None,
        gamma: float | None = None,
        initial_features: torch.Tensor | None = None,
        critic_step: ScheduleLike | None = None,
        actor_step: ScheduleLike = PowerSchedule(15.0, 0.7, 1e4),
        multiplier_step: ScheduleLike = PowerSchedule(0.02, 0.9, 1e4),
        perturbation: float = 1.5,
        actor_every: int = 100,
        steps_per_iteration: int = 1,
        theta_max: float = 3.0,
        lambda_max: float = 100.0,
        initial_theta: torch.Tensor | None = None,
        initial_multiplier: torch.Tensor | Sequence[float] | float | None = None,
        sync_perturbed_critic: bool = True,
        validate_timescales: bool = True,
        seed: int | torch.Generator | None = 0,
        dtype: torch.dtype = torch.float32,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        reward_key: NestedKey = ("next", "reward"),
        cost_key: NestedKey = ("next", "cost"),
        terminated_key: NestedKey = ("next", "terminated"),
    ) -> None:
        super().__init__()
        if not isinstance(policy, PolicyPopulation):
            raise TypeError(f"policy must be a PolicyPopulation; got {type(policy).__name__}.")
        if not isinstance(features, StateFeatures):
            raise TypeError(f"features must be a StateFeatures; got {type(features).__name__}.")
        batch = tuple(env.batch_size)
        if len(batch) != 1 or batch[0] < 2 or batch[0] % 2:
            raise ValueError(
                f"env must have batch size [2R] (R nominal then R perturbed copies); got {list(batch)}."
            )
        for name, v in (("actor_every", actor_every), ("steps_per_iteration", steps_per_iteration)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int; got {v!r}.")
        if not (perturbation > 0 and theta_max > 0 and lambda_max > 0):
            raise ValueError("perturbation, theta_max and lambda_max must be > 0.")
        self.env, self.policy, self.features = env, policy, features
        self.num_replicas = R = batch[0] // 2
        self.device, self.dtype = env.device, dtype
        model = optional_attribute(env, "model")

        if thresholds is None:
            thresholds = optional_attribute(env, "thresholds")
            if thresholds is None:
                raise ValueError("env has no thresholds attribute; pass thresholds=.")
        alpha = torch.as_tensor(thresholds, dtype=dtype).to(self.device)
        self.register_buffer("thresholds", alpha.reshape(1) if alpha.dim() == 0 else alpha)
        if self.thresholds.dim() != 1 or not torch.isfinite(self.thresholds).all():
            raise ValueError(f"thresholds must be a finite [K] vector; got shape {tuple(alpha.shape)}.")
        K = self.num_constraints
        if maximize is None:
            maximize = getattr(model, "maximize", True)
        self.maximize = bool(maximize)
        # The one sign flip: internally the Lagrangian is always maximised over theta.
        self._sign = 1.0 if self.maximize else -1.0
        self.gamma = float(env.gamma if gamma is None else gamma)
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must lie in [0, 1); got {self.gamma}.")

        if initial_features is None:
            if model is None:
                raise ValueError("env has no finite model: pass initial_features = E_beta[phi] [m].")
            states = torch.arange(model.num_states, device=self.device)
            phi_all = features.features(states).to(dtype)
            initial_features = model.initial.to(device=self.device, dtype=dtype) @ phi_all
        self.register_buffer("initial_features", torch.as_tensor(initial_features, dtype=dtype).to(self.device))
        if self.initial_features.shape != (features.dim,):
            raise ValueError(
                f"initial_features must have shape [{features.dim}]; got {tuple(self.initial_features.shape)}."
            )

        self.actor_step = as_step_size(actor_step, "actor_step")
        self.multiplier_step = as_step_size(multiplier_step, "multiplier_step")
        self.observation_key, self.action_key = observation_key, action_key
        self.reward_key, self.cost_key, self.terminated_key = reward_key, cost_key, terminated_key
        self._td = env.reset()
        if critic_step is None:
            self.feature_scale = self._mean_sq_feature_norm(model)
            critic_step = PowerSchedule(0.2 / max(1.0, self.feature_scale), 0.55, 1e4)
        else:
            self.feature_scale = None
        self.critic_step = as_step_size(critic_step, "critic_step")
        if validate_timescales and not check_timescales(self.critic_step, self.actor_step, self.multiplier_step):
            raise ValueError(
                "step sizes violate the timescale ordering c = o(b), b = o(a) (see check_timescales); "
                "pass validate_timescales=False to run with them anyway."
            )
        self.perturbation = float(perturbation)
        self.actor_every = actor_every
        self.steps_per_iteration = steps_per_iteration
        self.theta_max, self.lambda_max = float(theta_max), float(lambda_max)
        self.sync_perturbed_critic = bool(sync_perturbed_critic)

        self.generator = make_generator(seed, self.device)

        d, m = policy.param_dim, features.dim
        # The learned state lives in buffers (``named_buffers()``, ``.to()``); :meth:`state_dict` adds
        # the env state, generators and counters that a resumed run also needs.
        self.register_buffer("theta", self._per_replica(initial_theta, (d,), "initial_theta").clamp(
            -self.theta_max, self.theta_max))
        self.register_buffer("multiplier", self._per_replica(initial_multiplier, (K,), "initial_multiplier").clamp(
            0.0, self.lambda_max))
        self.register_buffer("critic", torch.zeros(2, R, m, dtype=dtype, device=self.device))  # [0] u, [1] u~
        self.register_buffer("constraint_critic", torch.zeros(R, m, K, dtype=dtype, device=self.device))
        self.register_buffer("Delta", rademacher((R, d), self.generator, dtype=dtype, device=self.device))
        self.num_updates = 0  # critic steps n (env steps of every copy)
        self.actor_updates = 0
        self.iteration = 0

    # ------------------------------------------------------------------ helpers
    def _mean_sq_feature_norm(self, model) -> float:
        """mean ||phi(s)||^2 over the model's states, or over the first reset's observations."""
        if model is not None:
            obs = torch.arange(model.num_states, device=self.device)
        else:
            obs = self._td.get(self.observation_key)
        phi = self.features.features(obs).to(torch.float64).reshape(obs.shape[0], -1)
        return float((phi ** 2).sum(-1).mean())

    def _check_finite(self, where: str) -> None:
        """Raise naming the first learned quantity that is no longer finite (the run diverged)."""
        parts = (("critic weights u (the Lagrangian critic)", self.critic[0]),
                 ("perturbed critic weights u~", self.critic[1]),
                 ("constraint critic weights w", self.constraint_critic),
                 ("actor parameters theta", self.theta), ("Lagrange multipliers lambda", self.multiplier))
        for name, value in parts:
            if not torch.isfinite(value).all():
                step = self.critic_step(self.num_updates)
                scale = self.feature_scale if self.feature_scale is not None else self._mean_sq_feature_norm(
                    getattr(self.env, "model", None))
                raise FloatingPointError(
                    f"the constrained actor-critic diverged {where} (critic step n = {self.num_updates}): the "
                    f"{name} are not finite. The TD(0) critics are stable while a(n) ||phi||^2 < 2; here "
                    f"a(n) = {step:.3g} and mean ||phi||^2 = {scale:.3g}. Pass a smaller critic_step (e.g. "
                    f"PowerSchedule({0.2 / max(1.0, scale):.3g}, 0.55, 1e4)), normalise the features, or lower "
                    "actor_step / multiplier_step if the critics are finite and theta or lambda diverged.")

    def _per_replica(self, x, shape: tuple[int, ...], name: str) -> torch.Tensor:
        R = self.num_replicas
        if x is None:
            return torch.zeros(R, *shape, dtype=self.dtype, device=self.device)
        t = torch.as_tensor(x, dtype=self.dtype).to(self.device)
        if t.dim() == 0 and shape == (1,):
            t = t.reshape(1)
        if tuple(t.shape) == shape:
            t = t.expand(R, *shape)
        if tuple(t.shape) != (R, *shape):
            raise ValueError(f"{name} must have shape {list(shape)} or {[R, *shape]}; got {list(t.shape)}.")
        return t.clone()

    @property
    def num_constraints(self) -> int:
        return self.thresholds.shape[0]

    @property
    def env_steps(self) -> int:
        """Env samples consumed so far, over both simulations and all replicas."""
        return self.num_updates * 2 * self.num_replicas

    @property
    def perturbed_theta(self) -> torch.Tensor:
        """``theta + delta Delta`` ``[R, d]``, the parameters of the perturbed simulation."""
        return self.theta + self.perturbation * self.Delta

    def _action_probs(self, obs: torch.Tensor) -> torch.Tensor:
        # The population API scores every member on every observation ([2R, 2R, A]); copy j
        # needs only member j, so take the diagonal (cheap for the replica counts used here).
        theta_all = torch.cat([self.theta, self.perturbed_theta])
        logits = self.policy.logits_from(theta_all, self.policy.preprocess(obs))
        idx = torch.arange(theta_all.shape[0], device=logits.device)
        logits = logits[idx, idx]
        # Softmax spelled out: torch.softmax runs a parallel_for even on a [2R, A] tensor,
        # which stalls for milliseconds per env step on a busy CPU; these ops stay serial.
        e = (logits - logits.amax(-1, keepdim=True)).exp()
        return e / e.sum(-1, keepdim=True)

    @property
    def policy_parameters(self) -> torch.Tensor:
        """The learned policy's parameters ``[d]``: replica 0's nominal ``theta`` (the trainer contract)."""
        return self.theta[0]

    def set_keys(self, **kwargs: NestedKey) -> "ConstrainedActorCritic":
        """Rename the env keys this trainer reads, as TorchRL losses do; returns self.

        Keys: ``observation``, ``action``, ``reward``, ``cost``, ``terminated``.
        """
        names = ("observation", "action", "reward", "cost", "terminated")
        for name, key in kwargs.items():
            if name not in names:
                raise ValueError(f"ConstrainedActorCritic has no key {name!r}; its keys are {sorted(names)}.")
            setattr(self, f"{name}_key", key)
        return self

    def policy_table(self, num_states: int) -> torch.Tensor:
        """Nominal policy tables ``[R, S, A]`` over the states ``0..S-1`` of a finite env."""
        return self.policy.log_probs(self.theta, torch.arange(num_states, device=self.device)).exp()

    # ------------------------------------------------------------------ estimates
    def replica_estimates(self) -> TensorDict:
        """Per-replica critic estimates at the start distribution, in the user's sign.

        Returns:
            TensorDict with batch size ``[R]``: ``"lagrangian"``, ``"lagrangian_perturbed"``,
            ``"value_estimate"``, ``"constraint_estimate"`` ``[R, K]``, ``"multiplier"``
            ``[R, K]``, ``"theta_norm"``. ``V_hat = s (L_int + lambda . G_hat)``, where the
            internal Lagrangian critic ``L_int`` estimates ``s V - lambda . G``.
        """
        L = self.critic @ self.initial_features  # [2, R], internal sign, without + lambda.alpha
        G = torch.einsum("m,rmk->rk", self.initial_features, self.constraint_critic)
        lam_alpha = self.multiplier @ self.thresholds
        s = self._sign
        return TensorDict(
            {
                # user sign: V - lambda (G - alpha) when maximising, V + lambda (G - alpha) when minimising
                "lagrangian": s * (L[0] + lam_alpha),
                "lagrangian_perturbed": s * (L[1] + lam_alpha),
                "value_estimate": s * (L[0] + (self.multiplier * G).sum(-1)),
                "constraint_estimate": G,
                "multiplier": self.multiplier.clone(),
                "theta_norm": self.theta.norm(dim=-1),
            },
            batch_size=[self.num_replicas],
        )

    # ------------------------------------------------------------------ loop
    def _transition(self) -> None:
        R, K = self.num_replicas, self.num_constraints
        n = self.num_updates
        td = self._td
        obs = td.get(self.observation_key)
        probs = self._action_probs(obs)  # [2R, A]
        try:
            action = torch.multinomial(probs, 1, generator=self.generator).squeeze(-1)
        except RuntimeError:  # torch's "probability tensor contains inf, nan": say what diverged
            self._check_finite("before an action draw")
            raise FloatingPointError("the actor's action probabilities are not finite although theta is: the "
                                     "policy's logits overflow at these observations; bound the policy's features.")
        td.set(self.action_key, action)
        td, next_root = self.env.step_and_maybe_reset(td)

        dt = self.dtype
        reward = td.get(self.reward_key).to(dt).reshape(2, R)
        cost = td.get(self.cost_key).to(dt).reshape(2, R, K)
        terminated = td.get(self.terminated_key, None)
        cont = torch.ones(2, R, dtype=dt, device=self.device)
        if terminated is not None:
            cont = (~terminated.reshape(2, R)).to(dt)
        phi = self.features.features(obs).to(dt).reshape(2, R, -1)
        phi_next = self.features.features(td.get(("next", self.observation_key))).to(dt).reshape(2, R, -1)

        a = self.critic_step(n)
        discount = self.gamma * cont  # [2, R]
        signal = self._sign * reward - (cost * self.multiplier).sum(-1)  # [2, R]
        u = self.critic
        td_err = signal + discount * (u * phi_next).sum(-1) - (u * phi).sum(-1)
        self.critic = u + a * td_err.unsqueeze(-1) * phi
        w = self.constraint_critic
        phi0, phin0 = phi[0], phi_next[0]
        td_c = (cost[0] + discount[0, :, None] * torch.einsum("rm,rmk->rk", phin0, w)
                - torch.einsum("rm,rmk->rk", phi0, w))  # [R, K]
        self.constraint_critic = w + a * phi0.unsqueeze(-1) * td_c.unsqueeze(1)

        self.num_updates = n + 1
        self._td = next_root
        if self.num_updates % self.actor_every == 0:
            self._actor_update(n)

    def _actor_update(self, n: int) -> None:
        self._check_finite("in the critics")  # every actor_every steps: cheap, and before theta is touched
        phi_beta = self.initial_features
        L = self.critic @ phi_beta  # [2, R]; the lambda.alpha term cancels in L~ - L
        G = torch.einsum("m,rmk->rk", phi_beta, self.constraint_critic)
        grad = (L[1] - L[0]).unsqueeze(-1) / (self.perturbation * self.Delta)
        self.theta = (self.theta + self.actor_step(n) * grad).clamp(-self.theta_max, self.theta_max)
        lam = self.multiplier + self.multiplier_step(n) * (G - self.thresholds)
        self.multiplier = lam.clamp(0.0, self.lambda_max)
        self.Delta = rademacher(self.Delta.shape, self.generator, dtype=self.dtype, device=self.device)
        if self.sync_perturbed_critic:
            self.critic = torch.stack([self.critic[0], self.critic[0]])
        self.actor_updates += 1

    @torch.no_grad()
    def step(self) -> TensorDict:
        """Run ``steps_per_iteration`` env steps with their updates; return the metrics.

        Returns:
            A TensorDict (batch size ``[]``) with ``"iteration"`` (0-based), ``"env_steps"``
            (total samples so far, both simulations and all replicas), ``"actor_updates"``,
            and the replica means of ``"lagrangian"``, ``"value_estimate"``,
            ``"constraint_estimate"`` [K], ``"multiplier"`` [K], ``"theta_norm"``
            (per-replica values: :meth:`replica_estimates`).
        """
        for _ in range(self.steps_per_iteration):
            self._transition()
        est = self.replica_estimates()
        metrics = {
            "iteration": torch.tensor(self.iteration),
            "env_steps": torch.tensor(self.env_steps),
            "actor_updates": torch.tensor(self.actor_updates),
        }
        for key in ("lagrangian", "value_estimate", "constraint_estimate", "multiplier", "theta_norm"):
            metrics[key] = est.get(key).mean(0)
        self.iteration += 1
        return TensorDict(metrics, batch_size=[])

    def run(self, iterations: int, callback: Callable[[TensorDict], bool | None] | None = None) -> TensorDict:
        """Run ``iterations`` steps; returns the stacked metrics (batch size ``[steps]``).

        Args:
            iterations: number of :meth:`step` calls.
            callback: called with each step's metrics; returning True stops early.
        """
        return run_trainer(self, iterations, callback)

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        """Parameters, multipliers, critics, env state, counters and generator states.

        The env's own sampling generator (``env.rng``, as :class:`~safe_cce_envs.finite.FiniteCMDPEnv`
        has) is saved too; for envs without one, exact resumption also needs the env's RNG.
        Only tensors, ints, dicts and None, so ``torch.load(..., weights_only=True)`` works.
        """
        env_rng = getattr(self.env, "rng", None)
        return {
            "theta": self.theta.clone(),
            "perturbation_direction": self.Delta.clone(),
            "multiplier": self.multiplier.clone(),
            "critic": self.critic.clone(),
            "constraint_critic": self.constraint_critic.clone(),
            "env_td": self._td.clone().to_dict(),
            "env_rng": env_rng.get_state() if isinstance(env_rng, torch.Generator) else None,
            "generator": self.generator.get_state(),
            "num_updates": self.num_updates,
            "actor_updates": self.actor_updates,
            "iteration": self.iteration,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict`; the trainer and env must be built with the same config."""
        for key, ref in (("theta", self.theta), ("perturbation_direction", self.Delta), ("multiplier", self.multiplier),
                         ("critic", self.critic), ("constraint_critic", self.constraint_critic)):
            if tuple(state[key].shape) != tuple(ref.shape):
                raise ValueError(f"state[{key!r}] has shape {tuple(state[key].shape)}, expected {tuple(ref.shape)}.")
        self.theta = state["theta"].to(device=self.device, dtype=self.dtype).clone()
        self.Delta = state["perturbation_direction"].to(device=self.device, dtype=self.dtype).clone()
        self.multiplier = state["multiplier"].to(device=self.device, dtype=self.dtype).clone()
        self.critic = state["critic"].to(device=self.device, dtype=self.dtype).clone()
        self.constraint_critic = state["constraint_critic"].to(device=self.device, dtype=self.dtype).clone()
        self._td = TensorDict(state["env_td"], batch_size=self.env.batch_size, device=self.device).clone()
        env_rng = getattr(self.env, "rng", None)
        if state.get("env_rng") is not None and isinstance(env_rng, torch.Generator):
            env_rng.set_state(state["env_rng"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])
        self.actor_updates = int(state["actor_updates"])
        self.iteration = int(state["iteration"])
