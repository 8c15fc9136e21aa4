"""Populations of softmax policies indexed by flat parameter vectors theta [N, d].

A population turns a batch of parameters and a batch of observations into the action
log-probabilities of every member on every observation in one call, which is what the
off-policy evaluators and the CEM trainer need. :meth:`PolicyPopulation.actor` takes one
member out as an ordinary TorchRL ``ProbabilisticActor`` that drives ``env.rollout`` or a
``Collector``.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import OneHot
from torchrl.modules import OneHotCategorical, ProbabilisticActor

from safe_cce.modules.action_specs import discrete_actions
from safe_cce.modules.features import OneHotFeatures, StateFeatures

__all__ = ["PolicyPopulation", "SoftmaxPopulation", "NeuralPopulation", "FactorizedPolicyNet"]


class PolicyPopulation(nn.Module):
    """Interface: a family of softmax policies over ``num_actions`` discrete actions.

    Subclasses define :attr:`param_dim`, :meth:`preprocess` (observation -> the input the
    logits need, computed once per dataset) and :meth:`logits_from` (parameters x inputs).

    Args:
        num_actions: number of discrete actions A.
        temperature: softmax temperature tau > 0 (logits are divided by it).
    """

    param_dim: int

    def __init__(self, num_actions: int, temperature: float = 1.0) -> None:
        super().__init__()
        if num_actions < 1:
            raise ValueError(f"num_actions must be >= 1, got {num_actions}.")
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}.")
        self.num_actions = int(num_actions)
        self.temperature = float(temperature)

    def preprocess(self, obs: torch.Tensor) -> torch.Tensor:
        return obs

    def logits_from(self, theta: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError

    def check_theta(self, theta: torch.Tensor) -> torch.Tensor:
        """Validate ``theta`` and return it as ``[N, d]`` (a single ``[d]`` vector becomes N = 1)."""
        if not isinstance(theta, torch.Tensor):
            raise TypeError(f"theta must be a torch.Tensor, got {type(theta).__name__}.")
        if theta.dim() == 1:
            theta = theta.unsqueeze(0)
        if theta.dim() != 2 or theta.shape[-1] != self.param_dim:
            raise ValueError(
                f"theta must have shape [N, {self.param_dim}] for this population "
                f"({type(self).__name__}); got {tuple(theta.shape)}."
            )
        if not torch.isfinite(theta).all():
            raise ValueError("theta contains NaN or inf.")
        return theta

    def log_probs(self, theta: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Action log-probabilities ``[N, *obs_batch, A]`` of every member on every observation."""
        return self.log_probs_from(theta, self.preprocess(obs))

    def log_probs_from(self, theta: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
        """As :meth:`log_probs`, from inputs already passed through :meth:`preprocess`."""
        return torch.log_softmax(self.logits_from(self.check_theta(theta), inputs), dim=-1)

    def log_probs_of_actions(self, theta: torch.Tensor, inputs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log pi_theta_n(a_t | x_t) ``[N, T]`` of integer ``actions [T]`` at preprocessed ``inputs [T, ...]``."""
        lp = self.log_probs_from(theta, inputs)
        return lp.gather(-1, actions.long().expand(lp.shape[0], -1).unsqueeze(-1)).squeeze(-1)

    def log_prob(self, theta: torch.Tensor, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log pi_theta_n(action | obs) ``[N, *obs_batch]`` for integer actions ``[*obs_batch]``."""
        lp = self.log_probs(theta, obs)
        idx = action.long().unsqueeze(0).expand(lp.shape[:-1]).unsqueeze(-1)
        return lp.gather(-1, idx).squeeze(-1)

    def actor(self, theta: torch.Tensor, *, in_key="observation", out_key="action", env=None) -> ProbabilisticActor:
        """One member as a TorchRL actor writing ``"logits"`` and a sampled ``"action"``.

        Sampling happens under ``set_exploration_type(ExplorationType.RANDOM)``; otherwise
        the actor plays the most likely action, as TorchRL actors do.

        Args:
            theta: ``[d]`` (or ``[1, d]``) parameters of the member.
            env: the env it will act in (optional). Its specs decide the encodings: a ``OneHot``
                observation spec (``GymEnv``'s default for a ``Discrete`` space) is read as state
                indices, and the actions are written as the action spec reads them (indices, one-hot,
                or torchrl's ``ActionDiscretizer`` encodings; :func:`~safe_cce.modules.action_specs.discrete_actions`);
                without it, observations are what the population reads and actions are indices
                (``GymEnv(..., categorical_action_encoding=True)``).

        Examples:
            >>> from torchrl.envs import GymEnv
            >>> env = GymEnv("FrozenLake-v1")  # one-hot observations and actions
            >>> pop = SoftmaxPopulation(OneHotFeatures(16), 4)
            >>> td = env.rollout(3, pop.actor(torch.zeros(64), env=env))
            >>> td["action"].shape, int(td["action"].sum())
            (torch.Size([3, 4]), 3)
        """
        theta = self.check_theta(theta)
        if theta.shape[0] != 1:
            raise ValueError(f"actor() takes one member's parameters, got {theta.shape[0]}.")
        one_hot_obs, distribution = False, torch.distributions.Categorical
        if env is not None:
            one_hot_obs = isinstance(env.observation_spec.get(in_key, None), OneHot)
            actions = discrete_actions(env.action_spec)
            if actions.num_actions != self.num_actions:
                raise ValueError(f"the env has {actions.num_actions} actions, this population {self.num_actions}.")
            distribution = _DISTRIBUTIONS[actions.encoding]
        module = TensorDictModule(_Member(self, theta[0], one_hot_obs), in_keys=[in_key], out_keys=["logits"])
        return ProbabilisticActor(
            module,
            in_keys=["logits"],
            out_keys=[out_key],
            distribution_class=distribution,
            return_log_prob=True,
        )


class _OneHotCategorical(OneHotCategorical):
    """torchrl's ``OneHotCategorical`` whose mode is one action on ties too (the first most likely, as
    ``Categorical``'s): torchrl's marks every tied action, which no env can step."""

    @property
    def mode(self) -> torch.Tensor:
        return torch.nn.functional.one_hot(self.logits.argmax(-1), self.logits.shape[-1])


class _BoolOneHotCategorical(_OneHotCategorical):
    """Boolean one-hot actions, as a one-box ``MultiOneHot`` spec (``ActionDiscretizer(categorical=False)``) reads."""

    def sample(self, sample_shape=torch.Size()) -> torch.Tensor:
        return super().sample(sample_shape).bool()

    @property
    def mode(self) -> torch.Tensor:
        return super().mode.bool()

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        return super().log_prob(value.to(self.logits.dtype))


class _BoxCategorical(torch.distributions.Categorical):
    """Index actions ``[..., 1]``, as a one-box ``MultiCategorical`` spec (``ActionDiscretizer``) reads."""

    def sample(self, sample_shape=torch.Size()) -> torch.Tensor:
        return super().sample(sample_shape).unsqueeze(-1)

    @property
    def mode(self) -> torch.Tensor:
        return super().mode.unsqueeze(-1)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return self.mode

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        return super().log_prob(value.squeeze(-1))


# the distribution that writes each encoding of discrete_actions()
_DISTRIBUTIONS = {"index": torch.distributions.Categorical, "one_hot": _OneHotCategorical,
                  "box_index": _BoxCategorical, "box_one_hot": _BoolOneHotCategorical}


class _Member(nn.Module):
    """Logits of one fixed member, for observations of any batch shape."""

    def __init__(self, population: PolicyPopulation, theta: torch.Tensor, one_hot_obs: bool = False) -> None:
        super().__init__()
        self.population = population
        self.one_hot_obs = one_hot_obs  # the env writes states one-hot: the population reads indices
        self.register_buffer("theta", theta.detach().clone())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        inputs = self.population.preprocess(obs.argmax(-1) if self.one_hot_obs else obs)
        return self.population.logits_from(self.theta.unsqueeze(0), inputs)[0]


class SoftmaxPopulation(PolicyPopulation):
    """Linear softmax policies pi_theta(a|s) = softmax_a(theta^T psi(s, a) / tau).

    psi(s, a) is one block of state features f(s) per action, so theta ``[d = A * F]`` reads
    as an ``[A, F]`` matrix and the logits are ``theta[a] . f(s) / tau``. With one-hot state
    features this is the tabular softmax (every randomized policy reachable in the limit).

    Args:
        features: the state feature map f (e.g. :class:`~safe_cce.modules.features.ChebyshevFeatures`).
        num_actions: A.
        temperature: tau > 0.

    Examples:
        >>> from safe_cce.modules.features import OneHotFeatures
        >>> pop = SoftmaxPopulation(OneHotFeatures(3), num_actions=2)
        >>> theta = torch.zeros(4, pop.param_dim)
        >>> pop.log_probs(theta, torch.tensor([0, 1, 2])).exp()[0, 0]
        tensor([0.5000, 0.5000])
    """

    def __init__(self, features: StateFeatures, num_actions: int, temperature: float = 1.0) -> None:
        super().__init__(num_actions, temperature)
        self.features = features
        self.feature_dim = features.dim
        self.param_dim = self.num_actions * self.feature_dim

    def preprocess(self, obs: torch.Tensor) -> torch.Tensor:
        if isinstance(self.features, OneHotFeatures):
            # tabular: keep the (validated) state indices; a gather replaces the one-hot matmul
            if obs.numel() and (obs.min() < 0 or obs.max() >= self.feature_dim):
                raise ValueError(f"state index out of range [0, {self.feature_dim}): got min {int(obs.min())}, max "
                                 f"{int(obs.max())}. This population's OneHotFeatures were built for "
                                 f"{self.feature_dim} states; build them with the env's number of states (its "
                                 "observation spec's n).")
            return obs.long()
        return self.features.features(obs)

    def logits_from(self, theta: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
        if isinstance(self.features, OneHotFeatures):
            w = theta.reshape(theta.shape[0], self.num_actions, self.feature_dim)
            return w[:, :, inputs].movedim(1, -1) / self.temperature
        if inputs.shape[-1] != self.feature_dim:
            raise ValueError(f"features have size {inputs.shape[-1]}, the population expects {self.feature_dim}.")
        w = theta.reshape(theta.shape[0], self.num_actions, self.feature_dim).to(inputs.dtype)
        batch = inputs.shape[:-1]
        flat = inputs.reshape(-1, self.feature_dim)
        logits = torch.einsum("naf,tf->nta", w, flat) / self.temperature
        return logits.reshape(theta.shape[0], *batch, self.num_actions)

    def log_probs_of_actions(self, theta: torch.Tensor, inputs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        if not isinstance(self.features, OneHotFeatures):
            return super().log_probs_of_actions(theta, inputs, actions)
        # tabular: normalise the [N, S, A] table once (S << T), then pick (s_t, a_t), instead of
        # normalising an [N, T, A] gather of it
        theta = self.check_theta(theta)
        w = theta.reshape(theta.shape[0], self.num_actions, self.feature_dim).transpose(1, 2) / self.temperature
        return torch.log_softmax(w, dim=-1)[:, inputs, actions.long()]

    def probs_table(self, theta: torch.Tensor, num_states: int) -> torch.Tensor:
        """Policy tables ``[N, S, A]`` over the state indices ``0..S-1`` of a finite env."""
        return self.log_probs(theta, torch.arange(num_states)).exp()


class NeuralPopulation(PolicyPopulation):
    """Softmax policies given by one network architecture and many flat parameter vectors.

    The network maps observations ``[..., D]`` to logits ``[..., A]``. Its parameters (not its
    buffers, which all members share) are read with ``TensorDict.from_module``; a flat ``theta [N, d]`` is unflattened into a
    batched parameter TensorDict ``[N]`` and the network is run for all members at once
    with ``torch.vmap`` over ``params.to_module(net)``.

    Args:
        network: any ``nn.Module`` producing logits of size ``num_actions``.
        num_actions: A.
        temperature: tau > 0.
        obs_scale: optional ``(low, high)`` bounds; observations are scaled to ``[-1, 1]``.
        num_states: S when the observations are state indices ``[...]`` but the network reads them
            one-hot ``[..., S]`` (the library's encoding of an env whose observation spec is
            ``OneHot``, as ``GymEnv`` writes a ``Discrete`` space, is the index): each index is
            turned back into the float one-hot row the network was written for.

    Examples:
        >>> net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 2))
        >>> pop = NeuralPopulation(net, num_actions=2)
        >>> theta = pop.initial_theta().expand(5, -1)
        >>> pop.log_probs(theta, torch.randn(7, 3)).shape
        torch.Size([5, 7, 2])
    """

    def __init__(self, network: nn.Module, num_actions: int, temperature: float = 1.0, obs_scale=None,
                 num_states: int | None = None) -> None:
        super().__init__(num_actions, temperature)
        if num_states is not None and obs_scale is not None:
            raise ValueError("obs_scale scales vector observations; num_states reads state indices one-hot: pass one.")
        self.network = network
        self.num_states = None if num_states is None else int(num_states)
        params = TensorDict.from_module(network).detach()
        # only parameters are searched over; buffers (running statistics, integer counters) stay
        # the network's own and are shared by every member
        names = {tuple(name.split(".")) for name, _ in network.named_parameters()}
        self._keys = [k for k in params.keys(include_nested=True, leaves_only=True)
                      if (k if isinstance(k, tuple) else (k,)) in names]
        if not self._keys:
            raise ValueError(f"{type(network).__name__} has no parameters to search over.")
        self._shapes = [params.get(k).shape for k in self._keys]
        self._numels = [math.prod(s) for s in self._shapes]
        self.param_dim = sum(self._numels)
        self._template = params.clone()
        if obs_scale is not None:
            low, high = (torch.as_tensor(b, dtype=torch.float32) for b in obs_scale)
            self.register_buffer("obs_low", low)
            self.register_buffer("obs_high", high)
        else:
            self.obs_low = self.obs_high = None

    def initial_theta(self) -> torch.Tensor:
        """The network's current parameters as one flat vector ``[d]``."""
        return self.flatten(TensorDict.from_module(self.network).detach())

    def flatten(self, params: TensorDict) -> torch.Tensor:
        """A parameter TensorDict (batch ``[*N]``) to flat vectors ``[*N, d]``."""
        batch = params.batch_size
        return torch.cat([params.get(k).reshape(*batch, -1) for k in self._keys], dim=-1)

    def unflatten(self, theta: torch.Tensor) -> TensorDict:
        """Flat vectors ``[N, d]`` to a parameter TensorDict with batch ``[N]``."""
        theta = self.check_theta(theta)
        n = theta.shape[0]
        chunks = theta.split(self._numels, dim=-1)
        out = TensorDict({}, batch_size=[n])
        for key, shape, chunk in zip(self._keys, self._shapes, chunks):
            # the search distribution may work in float64; the network keeps its own dtype
            out.set(key, chunk.reshape(n, *shape).to(self._template.get(key).dtype))
        return out

    def preprocess(self, obs: torch.Tensor) -> torch.Tensor:
        if self.num_states is not None:
            if obs.is_floating_point() or (obs.numel() and (obs.min() < 0 or obs.max() >= self.num_states)):
                raise ValueError(f"this population reads state indices in [0, {self.num_states}) (num_states="
                                 f"{self.num_states}); got {obs.dtype} {tuple(obs.shape)}.")
            return torch.nn.functional.one_hot(obs.long(), self.num_states).float()
        x = obs.float()
        if self.obs_low is not None:
            x = (2 * (x - self.obs_low) / (self.obs_high - self.obs_low) - 1).clamp(-1, 1)
        return x

    def logits_from(self, theta: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
        params = self.unflatten(theta)
        net = self.network

        def call(p, x):
            with p.to_module(net):
                return net(x)

        return torch.vmap(call, (0, None))(params, inputs) / self.temperature


class FactorizedPolicyNet(nn.Module):
    """Logits over a speed x steering grid from a one-hidden-layer tanh MLP.

    ``h = tanh(W_1 x + b_1)`` on the inputs ``x = obs[..., dims]``; the head gives ``Ns`` speed
    and ``Nd`` steering logits and the joint logit of action ``i * Nd + j`` is
    ``speed_i + steer_j`` (``factorized=True``), or the head gives all ``Ns * Nd`` logits directly
    (``factorized=False``).

    Args:
        num_speeds, num_steers: grid sizes.
        dims: observation coordinates read (after the population's scaling).
        hidden: hidden units.
        factorized: product head (default) or a plain joint head.

    Examples:
        >>> net = FactorizedPolicyNet(2, 3, dims=[0, 1])
        >>> logits = net(torch.zeros(4, 2))
        >>> logits.shape, bool(torch.allclose(logits.reshape(4, 2, 3).softmax(-1).sum(-1), torch.ones(4, 2)))
        (torch.Size([4, 6]), True)
    """

    def __init__(self, num_speeds: int, num_steers: int, *, dims: Sequence[int], hidden: int = 8,
                 factorized: bool = True) -> None:
        super().__init__()
        if hidden < 1:
            raise ValueError(f"hidden must be >= 1, got {hidden}.")
        self.num_speeds, self.num_steers, self.factorized = int(num_speeds), int(num_steers), bool(factorized)
        # a plain list, not a buffer: NeuralPopulation flattens every parameter *and buffer*
        self.dims = [int(d) for d in dims]
        self.hidden = nn.Linear(len(dims), hidden)
        out = num_speeds + num_steers if factorized else num_speeds * num_steers
        self.head = nn.Linear(hidden, out)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        h = torch.tanh(self.hidden(obs[..., self.dims]))
        z = self.head(h)
        if not self.factorized:
            return z
        speed, steer = z[..., : self.num_speeds], z[..., self.num_speeds :]
        return (speed.unsqueeze(-1) + steer.unsqueeze(-2)).flatten(-2)

