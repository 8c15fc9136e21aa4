"""Constrained actor-critic with SPSA gradients (after Bhatnagar 2010), the paper's CAC baseline.

The text of Bhatnagar (2010) was not available to us; this is the reconstruction described in
the project notes ("Baselines"). Deviations and free choices, all exposed as options:

- The constraint critics ``w_k`` run on the nominal simulation only (the perturbed one does not
  need them); the Lagrangian critics use the one-step signal ``r - sum_k lambda_k c_k``.
- The actor and the multipliers move every ``actor_every`` env steps (the critics every step);
  the perturbation ``Delta`` is held fixed in between and redrawn after each actor move. All
  three step sizes are indexed by the global critic step ``n``.
- ``sync_perturbed_critic`` (default on) copies the nominal Lagrangian critic into the
  perturbed one when ``Delta`` is redrawn, so the perturbed critic starts from an estimate that
  is O(delta) off instead of one tracking the *previous* perturbation; this cuts the variance
  of ``L~ - L`` (the difference then measures only what the new perturbation changed).
- The multipliers are capped at ``lambda_max`` (a projection onto ``[0, lambda_max]``, as the
  convergence proofs of such schemes assume a compact multiplier set).
- ``theta`` is projected on a box ``[-theta_max, theta_max]`` (default 3): with a tabular
  softmax a wider box lets the policy saturate, where the gradient vanishes and the actor
  cannot follow a rising multiplier back.
- Truncated env copies restart from ``beta`` (``env.step_and_maybe_reset``); TD targets
  bootstrap through truncation, since the task is infinite-horizon.
- A minimising objective (``maximize=False``) flips the sign of the reward internally; every
  reported metric is in the user's sign.
- The default step sizes were tuned on 10-state CMDPs (see the class docstring); the paper's
  settings are not known.

Reference:
    S. Bhatnagar, "An actor-critic algorithm with function approximation for discounted cost
    constrained Markov decision processes", Systems & Control Letters 59(12), 2010.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Callable, Sequence, Union

import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase

from safe_cce.features import StateFeatures
from safe_cce.policies import PolicyPopulation
from safe_cce._loop import run_steps
from envs.seeding import make_generator

__all__ = [
    "PowerSchedule",
    "TimescaleCheck",
    "check_timescales",
    "rademacher",
    "spsa_gradient",
    "ConstrainedActorCritic",
]

StepSize = Callable[[int], float]
StepSizeLike = Union[float, StepSize]
NestedKey = Union[str, tuple]


@dataclass(frozen=True)
class PowerSchedule:
    """Step size ``scale * (offset / (offset + n)) ** exponent``, i.e. ``~ n^-exponent``.

    ``offset = 1`` gives ``scale / (n + 1) ** exponent``; a larger offset keeps the step near
    ``scale`` for the first ``~offset`` updates before the power-law decay sets in. The
    Robbins-Monro conditions (``sum = inf``, ``sum of squares < inf``) hold for
    ``0.5 < exponent <= 1``.

    Examples:
        >>> PowerSchedule(1.0, 1.0)(3)
        0.25
    """

    scale: float
    exponent: float
    offset: float = 1.0

    def __post_init__(self) -> None:
        if not (self.scale > 0 and self.exponent >= 0 and self.offset > 0):
            raise ValueError(f"need scale > 0, exponent >= 0, offset > 0; got {self}.")

    def __call__(self, n: int) -> float:
        return self.scale * (self.offset / (self.offset + n)) ** self.exponent


def _as_step_size(x: StepSizeLike, name: str) -> StepSize:
    if callable(x):
        return x
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not x > 0:
        raise ValueError(f"{name} must be a positive number or a callable n -> step; got {x!r}.")
    value = float(x)
    return lambda n: value


@dataclass(frozen=True)
class TimescaleCheck:
    """Result of :func:`check_timescales` (truthy when ``ok``).

    Attributes:
        ok: both ratios are non-increasing on the grid and decay like a power of ``n`` at its end.
        n: ``[G]`` grid of update indices.
        b_over_a, c_over_b: ``[G]`` the ratios on that grid.
        tail_slopes: ``[2]`` log-log slopes of the two ratios over the last decade of the grid.
    """

    ok: bool
    n: torch.Tensor
    b_over_a: torch.Tensor
    c_over_b: torch.Tensor
    tail_slopes: torch.Tensor

    def __bool__(self) -> bool:
        return self.ok


def check_timescales(
    a: StepSizeLike,
    b: StepSizeLike,
    c: StepSizeLike,
    n_max: int = 10**8,
    *,
    num_points: int = 64,
    min_slope: float = 0.05,
) -> TimescaleCheck:
    """Check the three-timescale ordering ``c = o(b)``, ``b = o(a)`` numerically.

    On a geometric grid of ``n`` in ``[0, n_max]`` the ratios ``b(n)/a(n)`` and ``c(n)/b(n)``
    must never increase (up to float round-off), and over the last decade ``[n_max/10, n_max]``
    each must fall at least like ``n^-min_slope`` (log-log slope ``<= -min_slope``): the
    finite-horizon evidence that they go to 0. Constant or equally-decaying schedules fail.

    Args:
        a, b, c: critic, actor and multiplier step sizes (callables ``n -> float`` or numbers).
        n_max: last update index checked (>= 10).
        num_points: grid size.
        min_slope: required power-law decay rate of each ratio at the end of the grid.

    Returns:
        :class:`TimescaleCheck` (use ``bool(result)`` or ``result.ok``).

    Examples:
        >>> bool(check_timescales(PowerSchedule(1, 0.55), PowerSchedule(1, 0.8), PowerSchedule(1, 1.0)))
        True
        >>> bool(check_timescales(PowerSchedule(1, 0.8), PowerSchedule(1, 0.55), PowerSchedule(1, 1.0)))
        False
    """
    a, b, c = (_as_step_size(f, name) for f, name in ((a, "a"), (b, "b"), (c, "c")))
    if n_max < 10:
        raise ValueError(f"n_max must be >= 10; got {n_max}.")
    grid = torch.logspace(0, math.log10(n_max + 1), num_points, dtype=torch.float64).round() - 1
    grid = torch.unique(torch.cat([grid, torch.tensor([n_max / 10.0, float(n_max)], dtype=torch.float64).round()]))
    vals = torch.tensor([[a(int(n)), b(int(n)), c(int(n))] for n in grid.tolist()], dtype=torch.float64)
    if not (torch.isfinite(vals).all() and (vals > 0).all()):
        raise ValueError("step sizes must be finite and positive on [0, n_max].")
    ratios = torch.stack([vals[:, 1] / vals[:, 0], vals[:, 2] / vals[:, 1]])  # [2, G]
    monotone = bool((ratios[:, 1:] <= ratios[:, :-1] * (1 + 1e-9)).all())
    i0 = int((grid == round(n_max / 10.0)).nonzero()[0])
    slopes = (ratios[:, -1].log() - ratios[:, i0].log()) / math.log(grid[-1] / grid[i0])
    ok = monotone and bool((slopes <= -min_slope).all())
    return TimescaleCheck(ok=ok, n=grid.long(), b_over_a=ratios[0], c_over_b=ratios[1], tail_slopes=slopes)


def rademacher(shape: Sequence[int], generator: torch.Generator, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """Independent +-1 entries with probability 1/2 each, drawn from ``generator``."""
    bits = torch.randint(0, 2, tuple(shape), generator=generator, device=device)
    return (2 * bits - 1).to(dtype)


def spsa_gradient(
    f: Callable[[torch.Tensor], torch.Tensor],
    theta: torch.Tensor,
    delta: float,
    generator: torch.Generator,
    num_samples: int = 1,
    *,
    two_sided: bool = False,
) -> torch.Tensor:
    """Average of ``num_samples`` SPSA estimates of the gradient of ``f`` at ``theta``.

    One estimate is ``(f(theta + delta Delta) - f(theta)) / (delta Delta_i)`` for every
    coordinate ``i`` with Rademacher ``Delta`` (the one-sided form the actor uses: nominal and
    perturbed simulation), or ``(f(theta + delta Delta) - f(theta - delta Delta)) / (2 delta Delta_i)``
    when ``two_sided``. All perturbations are evaluated in one batched call of ``f``.

    Args:
        f: maps ``[..., d]`` to ``[...]``.
        theta: ``[*B, d]`` points (each row gets its own estimate).
        delta: perturbation size > 0.
        generator: source of the perturbations.
        num_samples: number of perturbations averaged.
        two_sided: use the symmetric difference.

    Returns:
        ``[*B, d]`` gradient estimates.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> est = spsa_gradient(lambda x: x @ torch.tensor([1.0, -2.0]), torch.zeros(2), 0.1, g, 8)
        >>> torch.allclose(est, torch.tensor([1.0, -2.0]), atol=1.5)
        True
    """
    if not delta > 0:
        raise ValueError(f"delta must be > 0; got {delta}.")
    if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
        raise ValueError(f"num_samples must be a positive int; got {num_samples!r}.")
    Delta = rademacher((num_samples, *theta.shape), generator, dtype=theta.dtype, device=theta.device)
    plus = f(theta + delta * Delta)  # [M, *B]
    if two_sided:
        diff = (plus - f(theta - delta * Delta)) / 2
    else:
        diff = plus - f(theta).unsqueeze(0)
    return (diff.unsqueeze(-1) / (delta * Delta)).mean(0)


class ConstrainedActorCritic:
    """Constrained actor-critic: TD(0) critics, SPSA actor, Lagrange-multiplier ascent.

    Maximises the Lagrangian ``L = V - sum_k lambda_k (G_k - alpha_k)`` over the policy
    parameters and minimises it over ``lambda >= 0`` on three timescales (critic ``a(n)``
    fastest, actor ``b(n)``, multipliers ``c(n)`` slowest). ``R`` independent replicas run in one
    batched env of batch ``[2R]``: copy ``i < R`` follows ``theta_i`` (nominal simulation), copy
    ``R + i`` follows ``theta_i + delta Delta_i`` (perturbed simulation). Each step samples all
    ``2R`` actions with one ``torch.multinomial`` call from the trainer's generator and moves
    every copy once; then, per replica,

    - Lagrangian critics (nominal ``u``, perturbed ``u~``, ``[R, m]``), on the signal
      ``s * r - lambda . c`` (``s = +1``, or ``-1`` when minimising):
      ``u <- u + a(n) (signal + gamma u.phi(s') - u.phi(s)) phi(s)``;
    - constraint critics ``w [R, m, K]`` on the nominal copy, same TD(0) on ``c_k``;
    - every ``actor_every`` steps, with ``phi_beta = E_beta[phi]`` and ``L = phi_beta.u``,
      ``L~ = phi_beta.u~``, ``G_hat = phi_beta.w``:
      ``theta <- clamp(theta + b(n) (L~ - L) / (delta Delta), -theta_max, theta_max)``,
      ``lambda <- clamp(lambda + c(n) (G_hat - alpha), 0, lambda_max)``, then ``Delta`` is
      redrawn.

    Truncated copies are reset by ``env.step_and_maybe_reset`` (to ``beta``), which keeps the
    start states visited; TD targets bootstrap through truncation (the task is
    infinite-horizon) and stop only at ``terminated``. See the module docstring for the
    deviations from Bhatnagar (2010).

    Args:
        env: a TorchRL env with batch size ``[2R]`` and discrete actions (e.g.
            :class:`~envs.finite.FiniteCMDPEnv`), emitting ``reward_key`` ``[2R, 1]`` and
            ``cost_key`` ``[2R, K]``.
        policy: a :class:`~safe_cce.policies.PolicyPopulation`; ``theta`` is its parameter.
        features: the critics' linear features ``phi`` (any
            :class:`~safe_cce.features.StateFeatures`).

    Keyword Args:
        thresholds: ``[K]`` constraint levels ``alpha``; defaults to ``env.thresholds``.
        maximize: objective direction; defaults to ``env.model.maximize`` (True without a model).
        gamma: discount; defaults to ``env.gamma``.
        initial_features: ``E_beta[phi]`` ``[m]``; defaults to ``phi`` averaged under
            ``env.model.initial`` (required for envs without a finite model).
        critic_step, actor_step, multiplier_step: ``a(n)``, ``b(n)``, ``c(n)`` as callables of
            the critic step ``n`` (or constants). Defaults: ``PowerSchedule(0.2, 0.55, 1e4)``,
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
        validate_timescales: raise if :func:`check_timescales` fails on the three schedules.
        seed: an int or a ``torch.Generator`` for actions and perturbations (checkpointed).
        dtype: floating dtype of parameters and critics.
        observation_key, action_key, reward_key, cost_key, terminated_key: env keys.

    Examples:
        >>> from envs import FiniteCMDPEnv
        >>> from envs.random_mdp import random_mdp_model
        >>> from safe_cce.features import OneHotFeatures
        >>> from safe_cce.policies import SoftmaxPopulation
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
        critic_step: StepSizeLike = PowerSchedule(0.2, 0.55, 1e4),
        actor_step: StepSizeLike = PowerSchedule(15.0, 0.7, 1e4),
        multiplier_step: StepSizeLike = PowerSchedule(0.02, 0.9, 1e4),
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
        model = getattr(env, "model", None)

        if thresholds is None:
            thresholds = getattr(env, "thresholds", None)
            if thresholds is None:
                raise ValueError("env has no thresholds attribute; pass thresholds=.")
        alpha = torch.as_tensor(thresholds, dtype=dtype).to(self.device)
        self.thresholds = alpha.reshape(1) if alpha.dim() == 0 else alpha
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
        self.initial_features = torch.as_tensor(initial_features, dtype=dtype).to(self.device)
        if self.initial_features.shape != (features.dim,):
            raise ValueError(
                f"initial_features must have shape [{features.dim}]; got {tuple(self.initial_features.shape)}."
            )

        self.critic_step = _as_step_size(critic_step, "critic_step")
        self.actor_step = _as_step_size(actor_step, "actor_step")
        self.multiplier_step = _as_step_size(multiplier_step, "multiplier_step")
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
        self.observation_key, self.action_key = observation_key, action_key
        self.reward_key, self.cost_key, self.terminated_key = reward_key, cost_key, terminated_key

        self.generator = make_generator(seed, self.device)

        d, m = policy.param_dim, features.dim
        self.theta = self._per_replica(initial_theta, (d,), "initial_theta").clamp(-self.theta_max, self.theta_max)
        self.multiplier = self._per_replica(initial_multiplier, (K,), "initial_multiplier").clamp(0.0, self.lambda_max)
        self.critic = torch.zeros(2, R, m, dtype=dtype, device=self.device)  # [0] nominal u, [1] perturbed u~
        self.constraint_critic = torch.zeros(R, m, K, dtype=dtype, device=self.device)
        self.Delta = rademacher((R, d), self.generator, dtype=dtype, device=self.device)
        self.num_updates = 0  # critic steps n (env steps of every copy)
        self.actor_updates = 0
        self.iteration = 0
        self._td = env.reset()

    # ------------------------------------------------------------------ helpers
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
        action = torch.multinomial(probs, 1, generator=self.generator).squeeze(-1)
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
        return run_steps(self.step, iterations, callback)

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        """Parameters, multipliers, critics, env state, counters and generator states.

        The env's own sampling generator (``env.rng``, as :class:`~envs.finite.FiniteCMDPEnv`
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
